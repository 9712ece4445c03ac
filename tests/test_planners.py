"""Planners and rollout on small, real cases (the IiwaBimanual scene, modest goals)."""

import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from factory.planning.greedy import GreedyConfig, greedy_search
from factory.planning.plan import CONTACT, TRANSIT, Plan, Segment
from factory.planning.plan_contact import Linearization
from factory.planning.rrt import Tree
from factory.sim.demo import make_demo
from factory.sim.mujoco_model import build_mujoco_world
from factory.sim.rollout import chunk_plan, rollout_plan

START = np.array([0.65, 0.0, 0.0])
SMALL = GreedyConfig(max_grasps=20, max_segments=8)


@pytest.fixture(scope="module")
def small_task(task):
    """The task with a goal 0.4 rad from the start pose, a couple of segments' work."""
    return replace(task, goal=START + np.array([0.0, 0.0, 0.4]))


@pytest.fixture(scope="module")
def start(task):
    return np.concatenate([START, task.park])


@pytest.fixture(scope="module")
def small_demo(small_task, start, cm):
    return make_demo(small_task, "greedy", seed=3, cm=cm, planner_cfg=SMALL, q0=start)


def test_greedy_rotates_the_cylinder_by_a_modest_angle(small_demo, small_task):
    plan = small_demo.plan
    assert plan.reached_goal
    dp, dr = small_task.pose_errors(plan.final_q[:3])
    assert dp < 0.05 and dr < 0.1
    assert plan.num_contact_segments >= 1
    assert plan.segments[0].kind == TRANSIT  # the arms first travel from the start to a grasp
    for seg in plan.segments:  # every planned command respects the joint limits
        assert np.all(seg.u >= small_task.scene.joint_limits()[0] - 1e-9)
        assert np.all(seg.u <= small_task.scene.joint_limits()[1] + 1e-9)
    # Transits hold the object still.
    for seg in plan.segments:
        if seg.kind == TRANSIT:
            assert np.allclose(seg.q[:, :3], seg.q[0, :3])


def test_rollout_of_a_plan_stays_close_to_the_plan(small_demo):
    ro = small_demo.rollout
    assert ro.accepted, ro.reject_reason
    for e in ro.episodes:
        k = max(0, min(e.contact_end, len(e)) - 1)  # end of the contact part
        gap = e.object_pose[: k + 1] - e.plan_object_pose[: k + 1]
        assert np.max(np.linalg.norm(gap[:, :2], axis=1)) < 0.06
        assert np.max(np.abs(gap[:, 2])) < 0.15
    assert ro.success  # 0.4 rad is met within the task's thresholds in MuJoCo too


_DEMO_HASH = """
import hashlib, numpy as np
from dataclasses import replace
from factory.sim.demo import make_demo
from factory.planning.greedy import GreedyConfig
from factory.tasks import get_task
t = get_task("iiwa_bimanual")
start = np.array([0.65, 0.0, 0.0])
d = make_demo(replace(t, goal=start + [0, 0, 0.4]), "greedy", 3,
              planner_cfg=GreedyConfig(max_grasps=20, max_segments=8), q0=np.concatenate([start, t.park]))
h = hashlib.sha256()
for e in d.rollout.episodes:
    for a in (e.object_pose, e.robot_q, e.action, e.plan_object_pose, e.plan_robot_q):
        h.update(np.ascontiguousarray(a).tobytes())
print(h.hexdigest())
"""


def test_same_seed_same_demo_bit_for_bit():
    """Two fresh processes, same seed: identical recorded arrays (executed and planned)."""
    runs = [
        subprocess.run([sys.executable, "-c", _DEMO_HASH], capture_output=True, text=True, check=True) for _ in range(2)
    ]
    assert runs[0].stdout.strip() == runs[1].stdout.strip() != ""


def test_rrt_nearest_uses_the_reachability_metric(cm, task):
    """A node a hair away in Euclidean terms but with arms far off loses to a reachable one."""
    n_o = 3
    tree = Tree(n_o, 4, regularization=1e-3)
    unreachable = Linearization(
        np.zeros((cm.nv, cm.n_robot)), np.array([0.60, 0.0, 0.0]), np.zeros(0), np.zeros((0, 6))
    )
    B = np.zeros((cm.nv, cm.n_robot))
    B[:3, :3] = np.eye(3) * 0.5  # one step can move the object a lot
    reachable = Linearization(B, np.array([0.50, 0.0, 0.0]), np.zeros(0), np.zeros((0, 6)))
    q = np.zeros(cm.nq)
    tree.add(q, q[3:], unreachable, -1, None)
    tree.add(q, q[3:], reachable, 0, None)
    s = np.array([0.61, 0.0, 0.05])
    assert np.linalg.norm(s - unreachable.base) < np.linalg.norm(s - reachable.base)
    assert tree.nearest(s) == 1


def _seg(kind, n, nq=9):
    q = np.zeros((n + 1, nq))
    q[:, 3:] = np.linspace(0, 0.1 * n, n + 1)[:, None]
    return Segment(kind, q, q[1:, 3:].copy())


def test_chunking_splits_at_regrasps():
    segs = (_seg(TRANSIT, 2), _seg(CONTACT, 3), _seg(TRANSIT, 2), _seg(CONTACT, 4), _seg(TRANSIT, 1), _seg(CONTACT, 2))
    plan = Plan("greedy", segs[0].q[0], segs, True, 0)
    chunks = chunk_plan(plan)
    assert [(c.contact is not None, c.transit is not None) for c in chunks] == [
        (False, True),
        (True, True),
        (True, True),
        (True, False),
    ]
    assert plan.num_contact_segments == 3 and plan.num_regrasps == 2
    q, u, k = chunks[1].steps()
    assert k == 3 and len(u) == 5 and len(q) == 6


def test_a_plan_that_leaves_the_pose_bounds_is_rejected(small_task, small_demo):
    # The same executed plan against bounds that its object path crosses.
    x = small_demo.rollout.episodes[-1].object_pose[:, 0]
    tight = replace(small_task, pose_ub=np.array([float(x.min()) + 1e-3, 0.35, np.pi]))
    ro = rollout_plan(tight, build_mujoco_world(tight.scene), small_demo.plan)
    assert not ro.accepted and "pose bounds" in ro.reject_reason


def test_greedy_fails_honestly_when_no_grasp_can_move_the_object(cm, task, start):
    # An object outside both arms' reach: no segment, no claim of success.
    far = np.concatenate([[1.6, 0.0, 0.0], task.park])
    plan = greedy_search(
        cm, replace(task, goal=np.array([1.6, 0.0, 0.4])), far, np.random.default_rng(0), GreedyConfig(max_grasps=3)
    )
    assert not plan.reached_goal and plan.num_contact_segments == 0


def test_contact_rrt_reaches_a_modest_goal_and_its_plan_alternates(cm, small_task, start):
    from factory.planning.rrt import RRTConfig, contact_rrt

    plan = contact_rrt(cm, small_task, start, np.random.default_rng(0), RRTConfig(max_nodes=400))
    assert plan.reached_goal and plan.iterations <= 400 + RRTConfig().refine_steps + 1
    dp, dr = small_task.pose_errors(plan.final_q[:3])
    assert dp < small_task.success_position and dr < small_task.success_orientation
    kinds = [s.kind for s in plan.segments]
    assert CONTACT in kinds
    assert all(a != b for a, b in zip(kinds, kinds[1:]))  # repeated regrasps were merged
    for prev, nxt in zip(plan.segments, plan.segments[1:]):  # segments join up
        assert np.allclose(prev.q[-1], nxt.q[0])


@pytest.mark.parametrize("execution", ["open-loop", "closed-loop"])
def test_a_long_greedy_segment_executes_as_planned(cm, task, start, execution):
    """A 30-step push toward the real goal, replayed alone in MuJoCo, ends where the plan says:
    within 2 cm, and with 85-115 % of the planned yaw change (bench/fidelity.py measures this on
    many segments)."""
    from factory.sim.rollout import RolloutConfig, execute_segment

    plan = greedy_search(cm, task, start, np.random.default_rng(0), GreedyConfig(max_segments=1))
    seg = next(s for s in plan.segments if s.kind == CONTACT)
    assert seg.num_steps >= 30
    planned = seg.q[-1][2] - seg.q[0][2]
    assert planned > 0.5  # it really turns the cylinder toward the goal
    ep = execute_segment(
        build_mujoco_world(task.scene), seg, task.data_dt, RolloutConfig(execution=execution), cm=cm, task=task
    )
    end = ep.object_pose[-1]
    assert np.hypot(*(end[:2] - seg.q[-1][:2])) < 0.02
    assert 0.85 < (end[2] - seg.q[0][2]) / planned < 1.15
    assert ep.max_tilt < 0.05


def test_greedy_segments_end_for_a_recorded_reason(small_demo):
    from factory.planning.greedy import SEGMENT_ENDS

    ends = small_demo.plan.info["segment_ends"]
    assert len(ends) == small_demo.plan.num_contact_segments and set(ends) <= set(SEGMENT_ENDS)
    assert ends[-1] == "goal"  # the plan reached its goal, so its last push ended there


def test_closed_loop_finishes_a_push_that_fell_short_open_loop(task, cm):
    """A demo whose replayed last push leaves the cylinder 0.29 rad short of the goal (open loop)
    meets the goal when that push is commanded from the executed state and finished."""
    from factory.sim.rollout import RolloutConfig

    seed = 8791420103021876647  # from a 100-demo dataset of job seed 7 (docs/datasets_and_entropy.md, "Consistent demonstrations")
    world = build_mujoco_world(task.scene)
    open_ = make_demo(task, "greedy", seed, cm=cm, world=world, rollout_cfg=RolloutConfig(execution="open-loop"))
    closed = make_demo(task, "greedy", seed, cm=cm, world=world, rollout_cfg=RolloutConfig(execution="closed-loop"))
    assert open_.plan.reached_goal and closed.plan.reached_goal
    assert open_.rollout.accepted and not open_.rollout.success
    assert closed.rollout.accepted and closed.rollout.success
    assert closed.rollout.orientation_error < 0.5 * task.success_orientation
