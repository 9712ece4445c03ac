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
from factory.contact.detection import clearance
from factory.errors import BadConfig
from factory.planning.greedy import GreedyConfig, greedy_search, push_segment, reached, transit_segment
from factory.planning.plan import CONTACT, TRANSIT, Plan, Segment
from factory.planning.plan_contact import ROUND_DECIMALS, PlanContactConfig, object_error, plan_contact
from factory.planning.regrasp import finger_regrasp
from factory.planning.roadmap_graph import build_graph, is_canonical, nearest_slot, shortest_path, slot_after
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
# hold index and middle, which cannot close on a cube far toward the thumb's side or the fingers;
# with these sets, tried until one closes, and a 0.45 rad abduction band every single finger
# closes at 24 of 25 cells of a 5 x 5 grid over the main split's +-3 cm square (docs/roadmap.md).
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
    push_support_points: int = 4  # Task.support_points of the pushes toward a slot
    # Times a query plans again from where a primitive that did not end at its anchored end left
    # the cube (its nearest slot, a new shortest path) before it gives up.
    max_replans: int = 3
    # The final lean (_lean): grasps tried, the palm contacts it keeps (1: a corner); and the
    # planner steps the fingers hold a cube that ends off a face for (_hold; each lasts at least
    # the rollout's min_step, 0.1 s: 1 s of holding in MuJoCo before the end is judged).
    lean_grasps: int = 12
    lean_support_points: int = 1
    hold_steps: int = 10
    # m, rad from a slot's nominal pose before a primitive: the cube is pushed back first when
    # further, and a push toward a slot arrives only this close. A stored primitive made again from
    # 1.5-2 cm off its nominal start mostly fails (its grasps miss or pass through the cube).
    recenter: tuple[float, float] = (0.006, 0.08)
    # PlanContact when a stored primitive is made again from the actual state (as closed-loop
    # execution in MuJoCo: no squeeze penalty, a trust region around the stored command, the task's
    # weights: with one weight on all six coordinates 1 cm weighed as much as 0.01 rad)
    tracking: PlanContactConfig = field(
        default_factory=lambda: PlanContactConfig(
            squeeze_weight=0.0, trust_region=0.04, selection="first", bounds_margin=0.0, weights=(1.0,)
        )
    )
    # Each transit of a primitive closes its fingers again onto the cube where it is (reclose_grasp),
    # along the stored line from the open hand, up to this multiple of the stored one's length.
    reclose: bool = True
    reclose_reach: float = 1.5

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
    (`failed` names the last primitive that did not end where it should; `made` lists those that
    did), "final adjustment"; "goal" when it reached it."""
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
    starts = {s for _, s in lib.primitives}
    goal_slot = nearest_slot(graph, Rotation.from_quat(goal[3:7]), canonical_only=False)

    def route(q_obj):
        """The wrist-side start (or None), the slot the cube is connected to, and the path."""
        wrist = _wrist_start(task, q_obj, cfg, starts)
        if wrist is None:
            # Nearest of all 48 slots: a start turned 30 degrees is 15 from a 45 degree slot.
            slot = nearest_slot(graph, Rotation.from_quat(q_obj[3:7]), canonical_only=False)
            return None, slot, shortest_path(graph, slot, goal_slot, rng)
        # A cube on the wrist side: its first primitive is the pitch built from there, which tips
        # it toward the fingers; then a shortest path from where the pitch leaves it.
        slot = nearest_slot(graph, Rotation.from_quat(q_obj[3:7]), canonical_only=True)
        first = ("pitch", slot_after(graph, slot, "pitch"))
        return wrist, slot, (first,) + shortest_path(graph, first[1], goal_slot, rng)

    def nominal(wrist, slot: int, q_obj) -> np.ndarray:  # where the next primitive starts from
        if wrist is not None:
            return se3.with_rotation(start_pose(task, wrist, cfg.library)[:3], graph.slots[slot])
        return _slot_pose(task, graph, slot, q_obj, cfg)

    def done(q) -> bool:  # a plan never leaves the goal's region once it is in it
        return reached(task, q[:n_o], cfg.connect.goal_fraction)

    def finish(q, stage: str) -> Plan:
        ok = reached(task, q[:n_o], cfg.connect.goal_fraction)
        info["stage"] = "goal" if ok else stage
        _hold(cm, task, segments, cfg)
        return Plan("roadmap", np.asarray(q0, float), tuple(segments), ok, calls[0], info)

    wrist, slot, path = route(q[:n_o])
    info["path"] = [k for k, _ in path]
    info["wrist_start"] = wrist
    info["made"] = []  # the primitives made, in order (after a failed one, the path from where it left the cube)
    info["replans"] = 0
    info["boundaries"] = []  # len(segments) after each primitive made: where an executor may plan again
    if done(q):
        info["connect_reached"] = True
        return finish(q, "goal")
    # The start connection: PlanContact toward the start slot's resting pose.
    q, ok = _push_to(cm, pusher, q, nominal(wrist, slot, q[:n_o]), rng, cfg, segments, calls)
    info["connect_reached"] = ok
    if not ok:
        # Nothing of the path was made: not a demo (the job counts it as a rejection).
        info["reject"] = "the start connection did not arrive"
        return finish(q, "connect")
    while path:
        if done(q):
            return finish(q, "goal")
        kind, nxt = path[0]
        q, ok = release(cm, task, q, segments)
        if not ok:
            return finish(q, "primitive")
        there = nominal(wrist, slot, q[:n_o])
        dp, dr = se3.pose_errors(q[:n_o], there)
        if dp > cfg.recenter[0] or dr > cfg.recenter[1]:
            q, ok = _push_to(cm, pusher, q, there, rng, cfg, segments, calls)
            if ok:
                q, ok = release(cm, task, q, segments)
            if not ok:
                return finish(q, "primitive")
        prim = lib.get(kind, wrist if wrist is not None else "canonical" if is_canonical(slot) else "turned")
        # Re-anchored at the pose the cube rests at now: the stored motion is a world-frame one,
        # and a uniform cube at any canonical (or 45 degree) orientation is the one it was built on.
        q, ok = _track(cm, task, q, prim.anchored(q[:n_o]), cfg, segments, calls, done)
        if done(q):
            return finish(q, "goal")
        if ok:
            info["made"].append(kind)
            info["boundaries"].append(len(segments))
            info["nodes_reached"] += 1
            wrist, slot, path = None, nxt, path[1:]
            continue
        # The primitive ended elsewhere: every state so far is the planning model's, so plan
        # again from where the cube comes to rest (its nearest slot, a new shortest path); a
        # push there that does not arrive is one more try, from where it left the cube.
        info["failed"] = kind + (" (wrist side)" if wrist is not None else "")  # the last primitive that failed
        while not ok:
            info["replans"] += 1
            if info["replans"] > cfg.max_replans:
                return finish(q, "primitive")
            q, ok = release(cm, task, q, segments)
            if not ok:
                return finish(q, "primitive")
            wrist, slot, path = route(q[:n_o])
            q, ok = _push_to(cm, pusher, q, nominal(wrist, slot, q[:n_o]), rng, cfg, segments, calls)
    q, _ = release(cm, task, q, segments)
    if not done(q):
        q, _ = _push_to(cm, pusher, q, goal, rng, cfg, segments, calls, final=True)  # the final adjustment
    if not done(q) and cfg.lean_grasps:
        n_lean = len(segments)
        q = _lean(cm, pusher, q, rng, cfg, segments, calls)
        info["leaned"] = len(segments) > n_lean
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
            if len(path) > 1:  # (a cube at rest already does not fall)
                segments.append(Segment(TRANSIT, fall, np.tile(open_, (len(path) - 1, 1))))
            q = fall[-1]
            continue
        if seg.kind == TRANSIT:
            # Let go from where the hand is now (it may differ from the stored hand), then close
            # the stored grasp's fingers again, along their stored synergies, onto the cube where
            # it is: the stored joints penetrate or miss a cube a few millimetres off.
            q, ok = release(cm, task, q, segments)
            if not ok:
                return q, False
            stored = seg.q[-1, n_o:]
            goal_joints = reclose_grasp(cm, rg, q[:n_o], stored, cfg) if cfg.reclose else stored
            if not rg.clear_of(cm, q[:n_o], [q[n_o:], goal_joints]):
                return q, False
            if not np.allclose(q[n_o:], goal_joints):
                segments.append(
                    Segment(TRANSIT, np.array([q, np.concatenate([q[:n_o], goal_joints])]), goal_joints[None].copy())
                )
                q = np.concatenate([q[:n_o], goal_joints])
            continue
        qs, us = [q], []
        lo, hi = cm.lower, cm.upper
        for k in range(seg.num_steps):
            calls[0] += 1
            # Around the stored command (moving it with the re-closed grasp was worse: 8 of 20
            # tuning plans against 12 of 20)
            u_ref = np.clip(seg.u[k], lo, hi)
            step = plan_contact(cm, task, qs[-1], seg.q[k + 1, :n_o], u_ref, cfg.tracking)
            if step is not None:
                qs.append(step.q_next)
                us.append(step.u)
                continue
            u_ref = np.round(u_ref, ROUND_DECIMALS)
            try:
                q_next = cm.exact_step(qs[-1], u_ref).q_next
            except SolverError:
                return q, False
            q_next[n_o:] = np.clip(q_next[n_o:], lo, hi)  # a joint stops at its limit
            qs.append(np.round(q_next, ROUND_DECIMALS))
            us.append(u_ref)
        segments.append(Segment(CONTACT, np.array(qs), np.array(us)))
        q = qs[-1]
    dp, dr = se3.pose_errors(q[:n_o], anchored[-1].q[-1, :n_o])
    return q, bool(dp < 3 * cfg.recenter[0] and dr < 3 * cfg.recenter[1])


def execution_regrasp(cm: ContactModel, task: Task, cfg: RoadmapConfig):
    """For a whole plan run without resets: each grasp closed again onto the cube where MuJoCo
    left it, as the query closes them in the planning model (None when `reclose` is off)."""
    if not cfg.reclose:
        return None
    rg = finger_regrasp(task)
    return lambda q_obj, joints: reclose_grasp(cm, rg, np.asarray(q_obj, float), np.asarray(joints, float), cfg)


def reclose_grasp(cm, rg, q_obj: np.ndarray, stored: np.ndarray, cfg: RoadmapConfig) -> np.ndarray:
    """The stored grasp's fingers closed again from the open hand onto the cube at q_obj: each
    finger that the stored grasp closes moves along its stored line from the open hand (up to
    `reclose_reach` times its length) to the first point where one of its contact spheres is the
    grasp gap from the cube; a finger that a knuckle or its base would reach first, or that the
    line never brings there, keeps its stored joints. (A march, then bisection: a line that long
    may pass through the cube, so bisection alone can land on its far side.)"""
    open_ = np.asarray(rg.open, float)
    x = np.concatenate([q_obj, open_])
    n_o = len(q_obj)
    gap, overlap = rg.grasp.gap, cfg.library.resting_overlap
    for f in rg.fingers(cm, tuple(rg.groups)):
        j = n_o + np.asarray(f.joints)
        line = stored[j - n_o] - open_[j - n_o]
        if np.allclose(line, 0.0, atol=1e-9):
            continue  # not part of the grasp

        def at(t, j=j, line=line, x=x):
            y = x.copy()
            y[j] = np.clip(open_[j - n_o] + t * line, cm.lower[j - n_o], cm.upper[j - n_o])
            return y

        def gaps(t, f=f, at=at):
            d = clearance(cm.pm, at(t))[0]
            return float(d[list(f.contact)].min()), float(d[list(f.spheres)].min())

        base = gaps(0.0)[1]  # a cube lying on the knuckles touches the open finger already
        floor = min(0.0, base) - 1e-9

        def closed(t, gaps=gaps, floor=floor):  # the contact spheres, or anything else, have arrived
            tip, near = gaps(t)
            return tip <= gap or (near <= gap and near < floor + gap)

        ts = np.linspace(0.0, cfg.reclose_reach, 31)
        hit = next((k for k in range(1, len(ts)) if closed(ts[k])), None)
        if hit is None:
            x[j] = stored[j - n_o]
            continue
        lo, hi = ts[hit - 1], ts[hit]
        for _ in range(rg.grasp.bisection_steps):
            mid = (lo + hi) / 2
            lo, hi = (lo, mid) if closed(mid) else (mid, hi)
        tip, near = gaps(hi)
        if rg.grasp.min_gap <= tip <= rg.grasp.max_gap and near >= min(rg.grasp.min_gap, -overlap):
            x = at(hi)
        else:
            x[j] = stored[j - n_o]
    return x[n_o:]


def _wrist_start(task: Task, q_obj: np.ndarray, cfg: RoadmapConfig, starts: set[str]) -> str | None:
    """The wrist-side pitch a start needs (None: the cube lies within `recenter` of the palm's
    centre along x, or toward the fingers): of the library's wrist-side starts (`starts`), the
    nearest not further toward the fingers than the cube by more than `recenter` (a push can take
    the cube toward the wrist, never back), else the furthest there is."""
    dx = float(q_obj[0] - start_pose(task, "canonical")[0])
    have = [(off, f"wrist{k}") for k, off in enumerate(cfg.library.wrist_offsets) if f"wrist{k}" in starts]
    if dx <= cfg.recenter[0] or not have:
        return None
    return next((name for off, name in have if off + cfg.recenter[0] >= dx), have[-1][1])


def _slot_pose(task: Task, graph, slot: int, q_obj: np.ndarray, cfg: RoadmapConfig) -> np.ndarray:
    """The slot's resting pose nearest the cube: its orientation, at the cube's own xy when that
    lies within `recenter` of the palm's centre, else at the centre."""
    rest = start_pose(task, "canonical")
    xy = np.asarray(q_obj[:2], float)
    if np.linalg.norm(xy - rest[:2]) > cfg.recenter[0]:
        xy = rest[:2]
    return se3.with_rotation([xy[0], xy[1], rest[2]], graph.slots[slot])


def _lean(cm, task, q, rng, cfg: RoadmapConfig, segments: list[Segment], calls: list[int]) -> np.ndarray:
    """The final lean: a goal that no resting cube meets (a Hard goal on an edge or a corner) is
    met by a cube the fingers hold tilted. From the cube let go where it is, `lean_grasps` grasps
    each push toward the goal itself with an edge or a corner on the palm (`lean_support_points`)
    and no regrasp after, since letting go drops a tilted cube; the push that ends nearest the
    goal is kept if it is nearer than the cube is now (the plan then ends held: _hold)."""
    n_o = cm.pm.n_obj_q
    opening: list[Segment] = []  # kept only if a lean is kept
    held, ok = release(cm, task, q, opening)
    if not ok:
        return q
    lt = replace(task, support_points=cfg.lean_support_points)
    rg = finger_regrasp(lt)
    g = cfg.connect
    best = None
    for _ in range(cfg.lean_grasps):
        grasp = rg.sample(cm, lt, held, rng, g)
        if grasp is None:
            continue
        push, _ = push_segment(cm, lt, np.concatenate([grasp.object_pose(held[:n_o]), grasp.q]), lt.goal, g)
        calls[0] += 0 if push is None else push.num_steps + 1
        if push is None:
            continue
        err = object_error(cm, lt, g.contact, push.q[-1][:n_o], lt.goal)
        if best is None or err < best[0]:
            best = (err, grasp, push)
        if reached(lt, push.q[-1][:n_o], g.goal_fraction):
            break
    if best is None or best[0] >= object_error(cm, lt, g.contact, q[:n_o], lt.goal):
        return q
    _, grasp, push = best
    path = rg.transit(cm, lt, held[:n_o], held[n_o:], grasp, rng, g)
    if path is None:
        return q
    segments.extend([*opening, transit_segment(held, path, n_o), push])
    return push.q[-1]


def _hold(cm, task: Task, segments: list[Segment], cfg: RoadmapConfig) -> None:
    """A plan that ends with the fingers holding the cube off a face (a lean, or a final push that
    left it tilted) ends with `hold_steps` planner steps of holding still: a contact segment whose
    command and state stay those of the last push (executed closed loop, each step a correction
    toward the held pose), so that its end is judged once the cube has been held, not as the last
    push lets go of it. Nothing is added when the cube rests on a face."""
    if not segments or segments[-1].kind != CONTACT:
        return
    last = segments[-1]
    if finger_regrasp(task).rests(cm, last.q[-1][: cm.pm.n_obj_q]):
        return
    n = max(1, cfg.hold_steps)
    segments.append(Segment(CONTACT, np.repeat(last.q[-1:], n + 1, axis=0), np.repeat(last.u[-1:], n, axis=0)))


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
        # A face stays on the palm (four contact points: an edge has three): a push from the side
        # that stands the cube on an edge leaves it where letting go topples it off the palm.
        sub = replace(sub, pose_ub=ub, support_points=max(task.support_points, cfg.push_support_points))
    plan = greedy_search(cm, sub, q, rng, cfg.connect if final else replace(cfg.connect, goal_fraction=fraction))
    segments.extend(plan.segments)
    calls[0] += plan.iterations
    return plan.final_q, plan.reached_goal
