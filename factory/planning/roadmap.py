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


# Finger sets of the connection, recentring and final adjustment pushes: the task's own sets all
# hold index and middle, which cannot close on a cube 1.5 cm toward the thumb's side or 3 cm toward
# the fingers (16 of 35 cells over the main split's +-3 cm square have no grasp with them; the thumb
# closes everywhere: ../shared/notes, measured again in docs/roadmap.md).
CONNECT_FINGERS: tuple[tuple[str, ...], ...] = (
    ("index", "middle", "thumb"),
    ("index", "middle", "ring", "thumb"),
    ("index", "ring", "thumb"),
    ("middle", "ring", "thumb"),
    ("ring", "thumb"),
)


def _connect_greedy() -> GreedyConfig:
    # No squeeze penalty: at 3 a 20 degree yaw at the centre found no push from 30 of 30 grasps,
    # at 0 one segment ends 4 mm and 0.04 rad away. 40 grasps: a connection that has not arrived
    # by then seldom does, and 200 cost 10-19 s (docs/roadmap.md).
    return GreedyConfig(
        max_grasps=40, goal_fraction=0.5, contact=PlanContactConfig(squeeze_weight=0.0, bounds_margin=0.0)
    )


@dataclass(frozen=True)
class RoadmapConfig:
    library: LibraryConfig = field(default_factory=LibraryConfig)
    # sha256 of the library a job was given (set by the job; None: the library built with
    # `library`, built here if missing)
    library_sha256: str | None = None
    # Greedy Search of the connection, the recentring pushes and the final adjustment.
    connect: GreedyConfig = field(default_factory=_connect_greedy)
    connect_fingers: tuple[tuple[str, ...], ...] = CONNECT_FINGERS
    connect_abduction: float = 0.45  # rad: HandGraspConfig.abduction of those pushes (the task's: 0.25)
    # m past the palm's centre toward the wrist (+x) that a push toward a slot may not take the
    # cube: nothing on this hand brings a cube back from the wrist side.
    wrist_bound: float = 0.005
    # m, rad from a slot's nominal pose before a primitive: the cube is pushed back first when
    # further, and a push toward a slot arrives only this close. A stored primitive made again from
    # 1.5-2 cm off its nominal start mostly fails (its grasps miss or pass through the cube).
    recenter: tuple[float, float] = (0.006, 0.08)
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
    v = cfg.recenter
    if len(v) != 2 or not all(np.isfinite(x) and x > 0 for x in v):
        raise BadConfig(f"RoadmapConfig.recenter must be two positive numbers (m, rad), got {v!r}")
    if not cfg.connect_fingers or not all(cfg.connect_fingers):
        raise BadConfig("RoadmapConfig.connect_fingers must name at least one non-empty finger set")
    if not 0 < cfg.connect_abduction <= np.pi / 2 or cfg.wrist_bound < 0:
        raise BadConfig("RoadmapConfig: connect_abduction must lie in (0, pi/2], wrist_bound be non-negative")


def roadmap_plan(cm: ContactModel, task: Task, q0: np.ndarray, rng: np.random.Generator, cfg: RoadmapConfig) -> Plan:
    """Plan from q0 to the task's goal through the roadmap (see the module docstring).

    `Plan.info["stage"]` says where a plan that does not reach its goal stopped: "connect", "primitive"
    (`nodes_reached` of the path made), "final adjustment"; "goal" when it reached it."""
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
    pusher = _pushing_task(task, cfg)
    # Nearest of all 48 slots: a start turned 30 degrees is 15 from a 45 degree slot.
    start_slot = nearest_slot(graph, Rotation.from_quat(q[3:7]), canonical_only=False)
    goal_slot = nearest_slot(graph, Rotation.from_quat(goal[3:7]), canonical_only=False)
    path = shortest_path(graph, start_slot, goal_slot, rng)
    info["path"] = [k for k, _ in path]

    def done(q) -> bool:  # a plan never leaves the goal's region once it is in it
        return reached(task, q[:n_o], cfg.connect.goal_fraction)

    def finish(q, stage: str) -> Plan:
        ok = reached(task, q[:n_o], cfg.connect.goal_fraction)
        info["stage"] = "goal" if ok else stage
        return Plan("roadmap", np.asarray(q0, float), tuple(segments), ok, calls[0], info)

    if done(q):
        info["connect_reached"] = True
        return finish(q, "goal")
    # The start connection: PlanContact toward the start slot's resting pose.
    q, ok = _push_to(cm, pusher, q, _slot_pose(task, graph, start_slot, q[:n_o], cfg), rng, cfg, segments, calls)
    info["connect_reached"] = ok
    if not ok:
        return finish(q, "connect")
    slot = start_slot
    for kind, nxt in path:
        if done(q):
            return finish(q, "goal")
        q, ok = release(cm, task, q, segments)
        if not ok:
            return finish(q, "primitive")
        nominal = _slot_pose(task, graph, slot, q[:n_o], cfg)
        dp, dr = se3.pose_errors(q[:n_o], nominal)
        if dp > cfg.recenter[0] or dr > cfg.recenter[1]:
            q, ok = _push_to(cm, pusher, q, nominal, rng, cfg, segments, calls)
            if ok:
                q, ok = release(cm, task, q, segments)
            if not ok:
                return finish(q, "primitive")
        prim = lib.get(kind, "canonical" if is_canonical(slot) else "turned")
        # Re-anchored at the pose the cube rests at now: the stored motion is a world-frame one,
        # and a uniform cube at any canonical (or 45 degree) orientation is the one it was built on.
        q, ok = _track(cm, task, q, prim.anchored(q[:n_o]), cfg, segments, calls, done)
        if done(q):
            return finish(q, "goal")
        if not ok:
            return finish(q, "primitive")
        slot = nxt
        info["nodes_reached"] += 1
    q, _ = release(cm, task, q, segments)
    if not done(q):
        q, _ = _push_to(cm, pusher, q, goal, rng, cfg, segments, calls, final=True)  # the final adjustment
    return finish(q, "final adjustment")


def _track(cm, task, q, anchored, cfg: RoadmapConfig, segments: list[Segment], calls: list[int], done=None):
    """A stored primitive, re-anchored, made again in the planning model from the actual state:
    each contact step is PlanContact toward the anchored next object pose, linearised around the
    stored command (the stored command's own step when no command improves), transits replay
    their commands with the cube held still, and a fall with the hand open is the settling
    model's from where the cube is. So every planned state is the planning model's, whatever the
    anchor's offset; False if the cube ends further than `recenter` x 3 from the anchored end.
    `done(q)`: stop after the first segment that ends with it true (the goal reached on the way)."""
    n_o = cm.pm.n_obj_q
    rg = finger_regrasp(task)
    for seg in anchored:
        if done is not None and len(segments) and done(q):
            return q, True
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


def _pushing_task(task: Task, cfg: RoadmapConfig) -> Task:
    """The task as the connection, recentring and final-adjustment pushes see it: the finger sets
    `connect_fingers` (the first of them, in a random order, that closes where the cube lies) with
    the abduction band `connect_abduction`; grasps of a cube lying on the knuckles as the library's."""
    hand = task.regrasp
    assert hand is not None, f"task {task.name} has no fingers"
    key = (id(hand), cfg.connect_fingers, cfg.connect_abduction, cfg.library.resting_overlap)
    hit = _PUSHING.get(key)
    if hit is None or hit[0] is not hand:
        grasp = {**hand.grasp, "abduction": cfg.connect_abduction, "resting_overlap": cfg.library.resting_overlap}
        pushing = replace(hand, finger_sets=cfg.connect_fingers, grasp=grasp, set_choice="first_that_closes")
        hit = _PUSHING[key] = (hand, pushing)  # the entry keeps `hand`: a later one with its id is not it
    return replace(task, regrasp=hit[1])


_PUSHING: dict[tuple, tuple] = {}


def _push_to(cm, task, q, target, rng, cfg: RoadmapConfig, segments: list[Segment], calls: list[int], final=False):
    """Greedy Search toward `target`; whether it got there: within `recenter` of a slot's pose, or
    the connection's fraction of the success thresholds for the goal (the final adjustment).
    Toward a slot, no push takes the cube further than `wrist_bound` past the target toward the wrist."""
    fraction = min(cfg.recenter[0] / task.success_position, cfg.recenter[1] / task.success_orientation)
    sub = replace(task, goal=target)
    if not final:
        ub = np.array(task.pose_ub, float)
        ub[0] = min(ub[0], float(target[0]) + cfg.wrist_bound)
        sub = replace(sub, pose_ub=ub)
    plan = greedy_search(cm, sub, q, rng, cfg.connect if final else replace(cfg.connect, goal_fraction=fraction))
    segments.extend(plan.segments)
    calls[0] += plan.iterations
    return plan.final_q, plan.reached_goal
