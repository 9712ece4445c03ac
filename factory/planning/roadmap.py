"""The roadmap planner (AllegroHand): connect the start to its nearest canonical orientation with
PlanContact, walk the 48-slot graph along a shortest path of pre-computed primitives (ties drawn
from the demo's seed), and finish with PlanContact toward the goal (the final adjustment).

Each primitive starts from the open hand with the cube resting on the palm. Before one, the
hand lets go where it is (a straight opening checked against the cube), the settling model says
where the cube comes to rest, and the stored primitive is re-anchored at that pose; when that
pose is further from the slot's nominal resting pose than `recenter`, a PlanContact push brings it
back first (the primitive's commands were planned from the nominal pose).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from factory import se3
from factory.contact import ContactModel, SolverError
from factory.errors import BadConfig
from factory.planning.greedy import GreedyConfig, greedy_search, reached
from factory.planning.plan import CONTACT, TRANSIT, Plan, Segment
from factory.planning.plan_contact import ROUND_DECIMALS, PlanContactConfig, plan_contact
from factory.planning.regrasp import finger_regrasp
from factory.planning.roadmap_graph import build_graph, is_canonical, nearest_slot, shortest_path
from factory.planning.roadmap_library import (
    LibraryConfig,
    LibraryMismatch,
    library_dir,
    load_library,
    release,
    start_pose,
)
from factory.tasks.base import Task


@dataclass(frozen=True)
class RoadmapConfig:
    library: LibraryConfig = field(default_factory=LibraryConfig)
    # sha256 of the library a job was given (set by the job; None: the library built with
    # `library`, built here if missing)
    library_sha256: str | None = None
    connect: GreedyConfig = field(
        default_factory=lambda: GreedyConfig(
            max_grasps=200, goal_fraction=0.5, contact=PlanContactConfig(keep_margin=True)
        )
    )
    # m, rad from a slot's nominal pose before a primitive: the cube is pushed back first when
    # further. A stored primitive made again from 1.5-2 cm off its nominal start mostly fails
    # (its grasps miss or pass through the cube; measured, docs/roadmap.md).
    recenter: tuple[float, float] = (0.006, 0.08)
    # m, rad: a push toward a slot that stops this close still counts as arrived; the primitive is
    # then re-anchored at the pose the cube reached (commands as stored)
    anchor_tolerance: tuple[float, float] = (0.02, 0.3)
    # PlanContact when a stored primitive is made again from the actual state (as closed-loop
    # execution in MuJoCo: no squeeze penalty, a small trust region around the stored command)
    tracking: PlanContactConfig = field(
        default_factory=lambda: PlanContactConfig(
            squeeze_weight=0.0, trust_region=0.04, selection="first", bounds_margin=0.0, weights=(1.0,)
        )
    )

    def __post_init__(self):
        _check(self)


def _check(cfg: RoadmapConfig) -> None:
    for name in ("recenter", "anchor_tolerance"):
        v = getattr(cfg, name)
        if len(v) != 2 or not all(np.isfinite(x) and x > 0 for x in v):
            raise BadConfig(f"RoadmapConfig.{name} must be two positive numbers (m, rad), got {v!r}")


def roadmap_plan(cm: ContactModel, task: Task, q0: np.ndarray, rng: np.random.Generator, cfg: RoadmapConfig) -> Plan:
    """Plan from q0 to the task's goal through the roadmap (see the module docstring)."""
    n_o = cm.pm.n_obj_q
    calls = [0]  # PlanContact calls, summed over the pushes
    lib = load_library(task, cfg.library, cfg.library_sha256)
    if lib is None:
        raise LibraryMismatch(
            f"no roadmap library {cfg.library.key(task)} in {library_dir()}; build it: factory roadmap build"
        )
    graph = build_graph(cfg.library.graph)
    goal = np.asarray(task.goal, float)
    segments: list[Segment] = []
    info: dict = {"library": lib.sha256, "path": [], "connect_reached": False, "nodes_reached": 0}
    q = np.asarray(q0, float)
    # Nearest of all 48 slots: a start turned 30 degrees is 15 from a 45 degree slot.
    start_slot = nearest_slot(graph, Rotation.from_quat(q[3:7]), canonical_only=False)
    goal_slot = nearest_slot(graph, Rotation.from_quat(goal[3:7]), canonical_only=False)
    path = shortest_path(graph, start_slot, goal_slot, rng)
    info["path"] = [k for k, _ in path]
    # The start connection: PlanContact toward the start slot's resting pose.
    q, ok = _push_to(cm, task, q, _slot_pose(task, graph, start_slot, q[:n_o], cfg), rng, cfg, segments, calls)
    info["connect_reached"] = ok
    slot = start_slot
    for kind, nxt in path if ok else ():
        q, ok = release(cm, task, q, segments)
        if not ok:
            break
        nominal = _slot_pose(task, graph, slot, q[:n_o], cfg)
        dp, dr = se3.pose_errors(q[:n_o], nominal)
        if dp > cfg.recenter[0] or dr > cfg.recenter[1]:
            q, ok = _push_to(cm, task, q, nominal, rng, cfg, segments, calls)
            if not ok:
                break
            q, ok = release(cm, task, q, segments)
            if not ok:
                break
        prim = lib.get(kind, "canonical" if is_canonical(slot) else "turned")
        # Re-anchored at the pose the cube rests at now: the stored motion is a world-frame one,
        # and a uniform cube at any canonical (or 45 degree) orientation is the one it was built on.
        q, ok = _track(cm, task, q, prim.anchored(q[:n_o]), cfg, segments, calls)
        if not ok:
            break
        slot = nxt
        info["nodes_reached"] += 1
    reached_goal = False
    if ok:
        q, _ = release(cm, task, q, segments)
        q, _ = _push_to(cm, task, q, goal, rng, cfg, segments, calls, final=True)  # the final adjustment
        reached_goal = reached(task, q[:n_o], cfg.connect.goal_fraction)
    return Plan("roadmap", np.asarray(q0, float), tuple(segments), reached_goal, calls[0], info)


def _track(cm, task, q, anchored, cfg: RoadmapConfig, segments: list[Segment], calls: list[int]):
    """A stored primitive, re-anchored, made again in the planning model from the actual state:
    each contact step is PlanContact toward the anchored next object pose, linearised around the
    stored command (the stored command's own step when no command improves), transits replay
    their commands with the cube held still, and a fall with the hand open is the settling
    model's from where the cube is. So every planned state is the planning model's, whatever the
    anchor's offset; False if the cube ends further than `recenter` x 3 from the anchored end."""
    n_o = cm.pm.n_obj_q
    rg = finger_regrasp(task)
    for seg in anchored:
        moves = not np.allclose(seg.q[0, :n_o], seg.q[-1, :n_o], atol=1e-9)
        if seg.kind == TRANSIT and moves:  # the settling fall (roadmap_library.release)
            path = rg.settle_path(cm, q[:n_o])
            if path is None:
                return q, False
            open_ = q[n_o:]
            fall = np.array([np.concatenate([p, open_]) for p in path])
            segments.append(Segment(TRANSIT, fall, np.tile(open_, (len(path) - 1, 1))))
            q = fall[-1]
            continue
        if seg.kind == TRANSIT:
            # Let go from where the hand is now (it may differ from the stored hand), then close
            # on the stored grasp along a line that never passes through the cube where it is.
            q, ok = release(cm, task, q, segments)
            goal_joints = seg.q[-1, n_o:]
            if not ok or not rg.clear_of(cm, q[:n_o], [q[n_o:], goal_joints]):
                return q, False
            if not np.allclose(q[n_o:], goal_joints):
                segments.append(
                    Segment(TRANSIT, np.array([q, np.concatenate([q[:n_o], goal_joints])]), goal_joints[None].copy())
                )
                q = np.concatenate([q[:n_o], goal_joints])
            continue
        qs, us = [q], []
        for k in range(seg.num_steps):
            calls[0] += 1
            step = plan_contact(cm, task, qs[-1], seg.q[k + 1, :n_o], seg.u[k], cfg.tracking)
            if step is not None:
                qs.append(step.q_next)
                us.append(step.u)
                continue
            try:
                qs.append(np.round(cm.exact_step(qs[-1], seg.u[k]).q_next, ROUND_DECIMALS))
            except SolverError:
                return q, False
            us.append(seg.u[k].copy())
        segments.append(Segment(CONTACT, np.array(qs), np.array(us)))
        q = qs[-1]
    dp, dr = se3.pose_errors(q[:n_o], anchored[-1].q[-1, :n_o])
    return q, bool(dp < 3 * cfg.recenter[0] and dr < 3 * cfg.recenter[1])


def _slot_pose(task: Task, graph, slot: int, q_obj: np.ndarray, cfg: RoadmapConfig) -> np.ndarray:
    """The slot's resting pose nearest the cube: its orientation, at the cube's own xy when that
    lies within `recenter` of the palm's centre, else at the centre."""
    rest = start_pose(task, "canonical")
    xy = np.asarray(q_obj[:2], float)
    if np.linalg.norm(xy - rest[:2]) > cfg.recenter[0]:
        xy = rest[:2]
    return se3.with_rotation([xy[0], xy[1], rest[2]], graph.slots[slot])


def _push_to(cm, task, q, target, rng, cfg: RoadmapConfig, segments: list[Segment], calls: list[int], final=False):
    """Greedy Search toward `target`; whether it got there (within the anchor tolerance, or the
    goal's own tolerance for the final adjustment)."""
    # Toward a slot: until within `recenter` (the primitive was planned from the nominal pose);
    # toward the goal: the connection's own fraction of the success thresholds.
    fraction = min(cfg.recenter[0] / task.success_position, cfg.recenter[1] / task.success_orientation)
    plan = greedy_search(
        cm, replace(task, goal=target), q, rng, cfg.connect if final else replace(cfg.connect, goal_fraction=fraction)
    )
    segments.extend(plan.segments)
    calls[0] += plan.iterations
    dp, dr = se3.pose_errors(plan.final_q[:7], target)
    near = dp < cfg.anchor_tolerance[0] and dr < cfg.anchor_tolerance[1]
    return plan.final_q, plan.reached_goal or (near and not final)
