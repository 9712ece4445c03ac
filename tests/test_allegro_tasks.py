"""The AllegroHand tasks: registration, goals, regrasps, Contact-RRT in SE(3) and the SE(3) data layout."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from factory import se3
from factory.contact import ContactModel
from factory.contact.detection import clearance
from factory.planning.regrasp import regrasp_of
from factory.tasks import TASKS, UnsupportedPair, check_pair, get_task


@pytest.fixture(scope="module")
def task():
    return get_task("allegro_hand_yaw")


@pytest.fixture(scope="module")
def cm(task):
    return ContactModel(task.scene)


def test_the_three_hand_tasks_have_their_goals_and_thresholds(task):
    assert {"allegro_hand_yaw", "allegro_hand_easy", "allegro_hand_hard"} <= set(TASKS.names())
    start = task.init_pose
    dp, dr = se3.pose_errors(start, task.goal)
    assert dp < 1e-12 and abs(dr - np.pi) < 1e-9  # 180 degrees about the vertical, in place
    assert abs(abs(se3.yaw(task.goal) - se3.yaw(start)) - np.pi) < 1e-9
    rng = np.random.default_rng(0)
    canon = se3.canonical_rotations()
    for name in ("allegro_hand_easy", "allegro_hand_hard"):
        t = get_task(name)
        assert (t.success_position, t.success_orientation) == (0.03, 0.4)
        goals = [t.sample_goal(rng) for _ in range(20)]
        for g in goals:
            se3.check_pose(g)  # unit quaternion
            # at the palm's centre, resting on the palm at the height its orientation needs
            top = start[2] - t.half_sizes[2]
            assert np.allclose(g[:2], start[:2])
            assert g[2] == pytest.approx(top + se3.resting_height(se3.rotation(g), t.half_sizes))
        if name == "allegro_hand_easy":  # a canonical orientation turned by at most 45 degrees of yaw
            for g in goals:
                r = se3.rotation(g)
                assert min((c.inv() * r).magnitude() for c in canon) <= np.pi / 4 + 1e-9
        assert len({tuple(np.round(g, 6)) for g in goals}) == 20  # drawn per demo
    # The fixed-goal task draws nothing for its goal.
    state = np.random.default_rng(1)
    assert task.sample_goal(state) is task.goal and state.random() == np.random.default_rng(1).random()


def test_a_planner_that_does_not_plan_the_task_is_refused_everywhere():
    from pydantic import ValidationError

    from schemas.job import JobSpec

    assert TASKS.get("allegro_hand_yaw").planners == ("greedy", "rrt", "roadmap")
    assert JobSpec(num_demos=1, task="allegro_hand_yaw", planner="rrt").planner == "rrt"
    assert JobSpec(num_demos=1, task="allegro_hand_easy").planner == "roadmap"  # the default for Easy and Hard
    with pytest.raises(ValidationError, match="planner 'greedy' does not plan task 'allegro_hand_easy'") as e:
        JobSpec(num_demos=1, task="allegro_hand_easy", planner="greedy")
    assert e.value.errors()[0]["loc"] == ("planner",)
    with pytest.raises(UnsupportedPair, match="planners for allegro_hand_hard: roadmap"):
        check_pair("allegro_hand_hard", "rrt")
    with pytest.raises(UnsupportedPair, match="planners for iiwa_bimanual: greedy, rrt"):
        check_pair("iiwa_bimanual", "roadmap")
    out = subprocess.run(
        [sys.executable, "-m", "api.cli", "plan", "--task", "allegro_hand_easy", "--planner", "greedy"],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2 and "does not plan task" in out.stderr
    out = subprocess.run(
        [sys.executable, "-m", "api.cli", "generate", "--task", "allegro_hand_hard", "--planner", "rrt"]
        + ["--num-demos", "1"],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2 and "--planner" in out.stderr and "does not plan task" in out.stderr


def test_free_object_poses_stay_continuous_and_bounded(task):
    rng = np.random.default_rng(3)
    poses = np.array([se3.yaw_goal(task.init_pose, a) for a in np.linspace(0, 2 * np.pi, 30)])
    flipped = poses.copy()
    flipped[::3, 3:] *= -1  # the same rotations with the other quaternion sign
    cont = task.continue_trajectory(flipped, poses[0])
    assert np.all(np.sum(cont[1:, 3:] * cont[:-1, 3:], axis=1) > 0)  # no sign jumps
    for a, b in zip(cont, poses):
        assert se3.pose_errors(a, b)[1] < 1e-9
    view = task.planar(cont)
    assert view.shape == (30, 3) and np.allclose(np.diff(view[:, 2]), 2 * np.pi / 29)  # yaw unwrapped
    assert task.within_bounds(task.init_pose)
    assert not task.within_bounds(task.init_pose - np.array([0, 0, 0.05, 0, 0, 0, 0]))  # fell off the palm
    for _ in range(10):
        p = task.sample_object_pose(rng)
        se3.check_pose(p)
        assert np.all(np.abs(p[:2] - task.init_pose[:2]) <= 0.005 + 1e-12) and abs(p[2] - task.init_pose[2]) < 1e-12
    with pytest.raises(se3.BadPose, match="unit"):
        task.pose_errors(np.array([0, 0, 0.1, 0, 0, 0, 2.0]))


def test_finger_regrasps_touch_the_cube_and_transits_keep_clear_of_it(task, cm):
    rg = regrasp_of(task)
    rng = np.random.default_rng(11)
    q = np.concatenate([task.init_pose, rg.open])
    grasps = [g for g in (rg.sample(cm, task, q, rng, None) for _ in range(12)) if g is not None]
    assert len(grasps) >= 4
    n_o = cm.pm.n_obj_q
    for a, b in zip(grasps[:-1], grasps[1:]):
        to_cube = clearance(cm.pm, np.concatenate([task.init_pose, b.q]))[0]
        assert -1e-9 <= to_cube.min() <= rg.grasp.max_gap
        path = rg.transit(cm, task, task.init_pose, a.q, b, rng, None)
        assert path is not None and np.allclose(path[0], a.q) and np.allclose(path[-1], b.q)
        for x, y in zip(path[:-1], path[1:]):
            for s in np.linspace(0, 1, 25):
                c = clearance(cm.pm, np.concatenate([task.init_pose, x + s * (y - x)]))[0].min()
                assert c >= -1e-4  # never inside the cube
    # A cube held up off the palm does not rest there; let go, it settles onto the palm, and the
    # regrasp is made there (its pose is the grasp's object pose).
    lifted = se3.yaw_goal(task.init_pose, 0.3) + np.array([0, 0, 0.02, 0, 0, 0, 0])
    assert not rg.rests(cm, lifted)
    down = rg.settle(cm, lifted)
    assert down is not None and rg.rests(cm, down)
    assert abs(down[2] - task.init_pose[2]) < 0.004 and se3.pose_errors(down, lifted)[1] < 0.05
    g = next(g for g in (rg.sample(cm, task, np.concatenate([lifted, rg.open]), rng, None) for _ in range(10)) if g)
    np.testing.assert_allclose(g.q_obj, down, atol=1e-12)
    assert q[:n_o].shape == (7,)


def test_a_short_contact_rrt_reaches_a_modest_yaw_goal(task, cm):
    from factory.planning.registry import task_settings
    from factory.planning.rrt import contact_rrt
    from factory.sim.demo import start_state

    rng = np.random.default_rng(2)
    q0 = start_state(cm, task, rng)
    near = replace(task, goal=se3.yaw_goal(q0[:7], 0.7))
    plan = contact_rrt(cm, near, q0, rng, replace(task_settings(task, "rrt"), max_nodes=1500))
    assert plan.reached_goal and plan.num_contact_segments >= 1
    assert near.is_success(plan.final_q[:7])
    turned = se3.yaw(plan.final_q[:7]) - se3.yaw(q0[:7])
    assert abs(turned - 0.7) < 0.4
    for seg in plan.segments:  # every planned state is a valid configuration
        for q in seg.q:
            assert abs(np.linalg.norm(q[3:7]) - 1.0) < 1e-9
            assert np.all(q[7:] >= cm.lower - 1e-9) and np.all(q[7:] <= cm.upper + 1e-9)


def test_the_se3_layout_round_trips_through_the_store(task, tmp_path):
    import zarr

    from factory.data.entropy import Grid, entropy_report
    from factory.data.store import write_layout
    from factory.planning.registry import task_settings
    from factory.sim.demo import make_demo
    from factory.sim.rollout import RolloutConfig

    demo = make_demo(
        task,
        "rrt",
        5,
        planner_cfg=replace(task_settings(task, "rrt"), max_nodes=300),
        rollout_cfg=RolloutConfig(execution="open-loop"),
    )
    eps = demo.rollout.episodes
    planned = np.concatenate([e.plan_object_pose for e in eps])  # sampled between the plan's knots
    np.testing.assert_allclose(np.linalg.norm(planned[:, 3:], axis=1), 1.0, atol=1e-12)
    pose = np.concatenate([e.object_pose for e in eps]).astype(np.float32)
    ends = np.cumsum([len(e) for e in eps]).astype(np.int64)
    meta = {
        "episode_ends": ends,
        "episode_demo": np.zeros(len(eps), np.int64),
        "episode_contact_end": ends - np.array([len(e) for e in eps]) + np.array([e.contact_end for e in eps]),
    }
    data = {"object_pose": pose, "robot_q": np.concatenate([e.robot_q for e in eps]).astype(np.float32)}
    write_layout(tmp_path / "ds", data, meta, {"object_pose": pose}, {"demo_goal": demo.goal[None]})
    g = zarr.open_group(tmp_path / "ds", mode="r")
    back = g["data/object_pose"][:]
    assert back.shape == (len(pose), 7) and back.dtype == np.float32
    np.testing.assert_array_equal(back, pose)
    np.testing.assert_allclose(np.linalg.norm(back[:, 3:], axis=1), 1.0, atol=1e-6)  # unit quaternions
    np.testing.assert_allclose(g["meta/demo_goal"][0], task.goal)
    assert np.all(np.sum(back[1:, 3:] * back[:-1, 3:], axis=1) > 0)  # sign-continuous within the demo
    rep = entropy_report(
        back,
        meta["episode_ends"],
        meta["episode_demo"],
        meta["episode_contact_end"],
        task.progress_distance,
        Grid.covering(task.pose_lb, task.pose_ub, task.entropy_cell_size),
        task.action_horizon,
        task.planar,
    )
    assert rep["velocity_linear"]["cells_with_data"] >= 1
    assert 0.0 <= rep["velocity_angular"]["mean"] <= 1.0
