"""Execute a plan in MuJoCo in chunks that reset to the planned state, and record demonstrations.

A chunk is one contact segment plus the transit after it (a leading transit, the approach from
the start configuration, is a chunk of its own with an empty contact part). Its planned commands
are laid on a timeline (each planner step lasts at least `min_step` and moves no joint faster than
`v_contact` in contact, `v_transit` in free motion); the command signal is sampled every `dt` and MuJoCo's position actuators track linear
ramps between consecutive samples, exactly as a policy's actions will be executed. Recorded per
sample: object pose [x, y, yaw unwrapped], robot joints, and the action = the command at the next
sample time. The planned trajectory is sampled on the same grid.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from factory.contact import ContactModel
from factory.errors import BadConfig, require_positive
from factory.planning.plan import CONTACT, TRANSIT, Plan, Segment
from factory.planning.plan_contact import PlanContactConfig, plan_contact
from factory.sim.mujoco_model import MujocoWorld, object_tilt
from factory.tasks import Task

EXECUTION_MODES = ("open-loop", "closed-loop")


@dataclass(frozen=True)
class RolloutConfig:
    """Timing of plan execution and acceptance limits."""

    # Slow in contact so the quasi-dynamic plan holds: at 0.5 rad/s the cylinder was measured
    # spinning on for 0.6 rad after release (low table friction); the reference used 0.1 rad/s.
    v_contact: float = 0.15  # rad/s, fastest commanded joint motion while pushing
    v_transit: float = 1.0  # rad/s in collision-free motion (0.5 made transits two thirds of a demo)
    min_step: float = 0.1  # s, shortest duration of one planner step
    max_tilt: float = 0.3  # rad; a cylinder tipped further is a failed execution
    # "open-loop": replay the planned commands (the paper's protocol). "closed-loop" (the default:
    # more executions meet the goal, docs/datasets_and_entropy.md, "Consistent demonstrations"): at every
    # planner step of a contact segment, PlanContact from the executed MuJoCo state toward the
    # plan's next object pose, around the planned command, and after the plan's last push up to
    # `finish_steps` more toward its final pose; transits replay as planned.
    execution: str = "closed-loop"
    finish_steps: int = 20  # closed loop: extra steps at most after the plan's last push

    def __post_init__(self):
        if self.execution not in EXECUTION_MODES:
            raise BadConfig(f"execution must be one of {', '.join(EXECUTION_MODES)}, got {self.execution!r}")
        require_positive(self, "v_contact", "v_transit", "min_step", "max_tilt")
        if self.finish_steps < 0:
            raise BadConfig(f"RolloutConfig.finish_steps must be non-negative, got {self.finish_steps}")


@dataclass(frozen=True)
class Chunk:
    """A contact segment (or None) and the transit that follows it (or None)."""

    contact: Segment | None
    transit: Segment | None

    def steps(self) -> tuple[np.ndarray, np.ndarray, int]:
        """Start configuration, commands (K, n), configurations after each command (K, nq), K_contact."""
        parts = [s for s in (self.contact, self.transit) if s is not None]
        q = np.concatenate([parts[0].q[:1]] + [s.q[1:] for s in parts])
        u = np.concatenate([s.u for s in parts])
        return q, u, 0 if self.contact is None else self.contact.num_steps


def chunk_plan(plan: Plan) -> list[Chunk]:
    """Cut a plan at the start of each contact segment."""
    chunks: list[Chunk] = []
    for seg in plan.segments:
        if seg.kind == CONTACT:
            chunks.append(Chunk(seg, None))
        elif chunks and chunks[-1].transit is None:
            chunks[-1] = Chunk(chunks[-1].contact, seg)
        else:
            chunks.append(Chunk(None, seg))
    return chunks


@dataclass(frozen=True)
class Episode:
    """One executed chunk sampled every dt, with its plan on the same grid."""

    object_pose: np.ndarray  # (T, 3)
    robot_q: np.ndarray  # (T, n_robot)
    action: np.ndarray  # (T, n_robot)
    contact_end: int  # samples [0, contact_end) belong to the contact segment
    plan_object_pose: np.ndarray
    plan_robot_q: np.ndarray
    max_tilt: float
    # MuJoCo's bad-state warnings while the chunk ran: MuJoCo answers a non-finite acceleration,
    # position or velocity by resetting the whole world to its default state and carrying on, so
    # a chunk with any of them holds a teleported object, not physics.
    divergences: int = 0

    def __len__(self) -> int:
        return len(self.action)


# The warnings MuJoCo raises (and then resets the world) when its state stops being finite.
DIVERGENCE_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
)


def clear_divergences(world: MujocoWorld) -> None:
    """Zero the divergence warnings' counters: MuJoCo keeps them across resets of our own."""
    for w in DIVERGENCE_WARNINGS:
        world.data.warning[w].number = 0


def divergences(world: MujocoWorld) -> int:
    """How many divergence warnings MuJoCo raised since `clear_divergences`."""
    return int(sum(world.data.warning[w].number for w in DIVERGENCE_WARNINGS))


def timeline(q: np.ndarray, u: np.ndarray, n_o: int, k_contact: int, cfg: RolloutConfig) -> np.ndarray:
    """Knot times (K + 1,) of a chunk's steps (the first k_contact in contact), starting at 0."""
    prev = np.vstack([q[:1, n_o:], u[:-1]])
    # The release of the squeeze (the first transit step) is slow too: the contact forces fall
    # gradually instead of letting the cylinder spring away.
    v = np.where(np.arange(len(u)) <= k_contact, cfg.v_contact, cfg.v_transit)
    dur = np.maximum(cfg.min_step, np.max(np.abs(u - prev), axis=1) / v)
    return np.concatenate([[0.0], np.cumsum(dur)])


def _interp(t_query: np.ndarray, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t_query, t, values[:, j]) for j in range(values.shape[1])], axis=1)


def knot_samples(chunk: Chunk, dt: float, cfg: RolloutConfig, n_o: int) -> np.ndarray:
    """Index of the recorded sample at (or just after) each knot time of an open-loop chunk."""
    q, u, k_contact = chunk.steps()
    t = timeline(q, u, n_o, k_contact, cfg)
    return np.ceil(t / dt - 1e-9).astype(int)


def execute_segment(
    world: MujocoWorld,
    seg: Segment,
    dt: float,
    cfg: RolloutConfig,
    task: Task,
    settle_steps: int = 5,
    cm: ContactModel | None = None,
) -> Episode:
    """One contact segment alone from its planned start, its last command then held for
    `settle_steps` planner steps (min_step each) so that its end is judged once the arms have
    caught up (how bench/fidelity.py measures drift)."""
    hold = Segment(
        TRANSIT, np.repeat(seg.q[-1:], settle_steps + 1, axis=0), np.repeat(seg.u[-1:], settle_steps, axis=0)
    )
    return execute_chunk(world, Chunk(seg, hold), dt, cfg, task, cm)


def execute_chunk(
    world: MujocoWorld,
    chunk: Chunk,
    dt: float,
    cfg: RolloutConfig,
    task: Task,
    cm: ContactModel | None = None,
) -> Episode:
    """Reset to the chunk's planned start and track its commands, sampling every dt.

    Closed-loop execution needs the planner's contact model `cm`.
    """
    if cfg.execution == "closed-loop" and chunk.contact is not None:
        if cm is None:
            raise BadConfig("closed-loop execution needs the contact model")
        return _execute_closed_loop(world, chunk, dt, cfg, cm, task)
    q, u, k_contact = chunk.steps()
    n_o = world.n_obj_q
    t = timeline(q, u, n_o, k_contact, cfg)
    n = int(np.ceil(t[-1] / dt - 1e-9)) + 1
    grid = np.arange(n) * dt
    cmd = _interp(np.minimum(grid + dt, t[-1]), t, np.vstack([q[:1, n_o:], u]))
    plan_q = _interp(np.minimum(grid, t[-1]), t, q)
    world.set_plan_state(q[0])
    clear_divergences(world)
    states, tilt = [], 0.0
    prev = q[0, n_o:]
    for i in range(n):
        states.append(world.plan_state())
        tilt = max(tilt, object_tilt(world))
        world.track(prev, cmd[i], dt)
        prev = cmd[i]
    contact_end = int(np.searchsorted(grid, t[k_contact] - 1e-9))
    return _episode(task, world, np.array(states), cmd, contact_end, plan_q, q[0], tilt)


def _episode(task: Task, world: MujocoWorld, states, cmd, contact_end, plan_q, q0, tilt) -> Episode:
    n_o = world.n_obj_q
    obj = task.continue_trajectory(states[:, :n_o], q0[:n_o])  # on the plan's branch (unwrapped yaw)
    plan_obj = task.normalized(plan_q[:, :n_o])  # (sampled between knots)
    return Episode(
        obj, states[:, n_o:], np.asarray(cmd), contact_end, plan_obj, plan_q[:, n_o:], tilt, divergences(world)
    )


def _execute_closed_loop(
    world: MujocoWorld, chunk: Chunk, dt: float, cfg: RolloutConfig, cm: ContactModel, task: Task
) -> Episode:
    """Contact steps commanded from the executed state; each step lasts whole samples of dt."""
    n_o = world.n_obj_q
    seg = chunk.contact
    assert seg is not None, "closed-loop execution needs a contact segment"
    world.set_plan_state(seg.q[0])
    clear_divergences(world)
    states: list[np.ndarray] = []
    cmds: list[np.ndarray] = []
    plan_q: list[np.ndarray] = []
    tilt = 0.0
    prev = seg.q[0, n_o:]

    def run(u_to, n_samples, q_from, q_to):
        nonlocal prev, tilt
        for k in range(1, n_samples + 1):
            target = prev + (u_to - prev) * (k / n_samples)
            states.append(world.plan_state())
            plan_q.append(q_from + (q_to - q_from) * ((k - 1) / n_samples))
            tilt = max(tilt, object_tilt(world))
            world.track(cmds[-1] if cmds else prev, target, dt)
            cmds.append(target)
        prev = u_to

    for k in range(seg.num_steps):
        u_plan = seg.u[k]
        step = plan_contact(cm, task, _executed_q(world, cm, task, seg.q[k]), seg.q[k + 1][:n_o], u_plan, TRACKING)
        u = u_plan if step is None else step.u
        dur = max(cfg.min_step, float(np.max(np.abs(u - prev))) / cfg.v_contact)
        run(u, max(1, int(np.ceil(dur / dt - 1e-9))), seg.q[k], seg.q[k + 1])
    if chunk.transit is None:
        # The plan's last push: keep pushing from the executed state toward its final pose while
        # that improves, so an execution that fell short of the plan still finishes the task.
        target = seg.q[-1][:n_o]
        for _ in range(cfg.finish_steps):
            step = plan_contact(cm, task, _executed_q(world, cm, task, seg.q[-1]), target, prev, FINISHING)
            if step is None or step.approach:
                break
            dur = max(cfg.min_step, float(np.max(np.abs(step.u - prev))) / cfg.v_contact)
            run(step.u, max(1, int(np.ceil(dur / dt - 1e-9))), seg.q[-1], seg.q[-1])
    contact_end = len(cmds)
    if chunk.transit is not None:
        tr = chunk.transit
        t = timeline(tr.q, tr.u, n_o, 0, cfg)  # first step (the release) slow, as in open loop
        for k in range(tr.num_steps):
            run(tr.u[k], max(1, int(np.ceil((t[k + 1] - t[k]) / dt - 1e-9))), tr.q[k], tr.q[k + 1])
    # The last sample: the state after the final command, holding it.
    states.append(world.plan_state())
    plan_q.append((chunk.transit or seg).q[-1])
    tilt = max(tilt, object_tilt(world))
    cmds.append(prev)
    world.track(prev, prev, dt)
    return _episode(task, world, np.array(states), np.array(cmds), contact_end, np.array(plan_q), seg.q[0], tilt)


def _executed_q(world: MujocoWorld, cm: ContactModel, task: Task, q_plan: np.ndarray) -> np.ndarray:
    """The executed state as a planner configuration: yaw on the plan's unwrapped branch, joints
    clipped into their limits (contact can push a joint a hair past one)."""
    q = world.plan_state()
    n_o = world.n_obj_q
    q[:n_o] = task.continue_pose(q[:n_o], q_plan[:n_o])
    q[n_o:] = np.clip(q[n_o:], cm.lower, cm.upper)
    return q


# Finishing steps aim at a fixed pose from wherever execution left the object: PlanContact's own
# acceptance test (a real improvement of the weighted error) decides when to stop.
FINISHING = PlanContactConfig(trust_region=0.04, min_trust_region=0.005, squeeze_weight=0.0, weights=(1.0,))
# PlanContact as a tracking controller: a tighter trust region than planning since the command
# only corrects the plan's own, and no squeeze penalty: in MuJoCo the joints lag their commands,
# so u - q_a is large while the arms move and penalising it would hold the push back.
TRACKING = PlanContactConfig(
    trust_region=0.04, min_trust_region=0.005, min_improvement=0.0, squeeze_weight=0.0, weights=(1.0,)
)


@dataclass(frozen=True)
class Rollout:
    """All executed chunks of a plan and the verdicts on them."""

    episodes: tuple[Episode, ...]
    accepted: bool  # some data; no divergence; every object position inside the pose bounds; upright
    reject_reason: str
    success: bool
    position_error: float
    orientation_error: float

    @property
    def num_steps(self) -> int:
        return sum(len(e) for e in self.episodes)


def rollout_plan(
    task: Task, world: MujocoWorld, plan: Plan, cfg: RolloutConfig = RolloutConfig(), cm: ContactModel | None = None
) -> Rollout:
    """Execute every chunk of `plan` and judge the result (closed loop uses `cm`, built if not given)."""
    if cfg.execution == "closed-loop" and cm is None:
        cm = ContactModel(task.scene)
    episodes = tuple(execute_chunk(world, c, task.data_dt, cfg, task, cm) for c in chunk_plan(plan))
    # A demo is published only with data: a plan with no chunks (planning found no segment) or a
    # chunk without samples is a rejection, not an empty demo.
    reason = "" if episodes else "the plan has no chunks to execute"
    for i, e in enumerate(episodes):
        if len(e) == 0:
            reason = f"chunk {i}: no samples"
            break
        if e.divergences:
            reason = f"chunk {i}: the simulation diverged (MuJoCo reset its state {e.divergences} times)"
            break
        inside = [task.within_bounds(p) for p in e.object_pose]
        if not all(inside):
            reason = f"chunk {i}: the object left the pose bounds at sample {inside.index(False)}"
            break
        if task.upright and e.max_tilt > cfg.max_tilt:
            reason = f"chunk {i}: the object tipped over ({e.max_tilt:.2f} rad)"
            break
    final = episodes[-1].object_pose[-1] if episodes else plan.q0[: world.n_obj_q]
    dp, dr = task.pose_errors(final)
    return Rollout(episodes, not reason, reason, task.is_success(final), dp, dr)


# --- The plan executed once, with no reset between chunks -----------------------------------
#
# `rollout_plan` resets MuJoCo to each chunk's *planned* start, so its success figure judges only
# the last push from its planned state. A policy faces the plan's moves chained: every chunk
# starts where the previous one left the world. `execute_without_resets` measures that.


@dataclass(frozen=True)
class NoResetOutcome:
    """The whole plan executed once in MuJoCo from its start state, no reset between chunks."""

    execution: str  # the RolloutConfig's mode the chunks ran under
    final_pose: np.ndarray  # the object's last recorded pose (as rollout_plan takes it; yaw unwrapped)
    final_state: np.ndarray  # the planner configuration of the world after the last command
    chunk_starts: tuple[np.ndarray, ...]  # the world's planner configuration as each chunk began
    position_error: float  # task.pose_errors(final_pose)
    orientation_error: float
    reached_goal: bool  # task.is_success(final_pose)
    within_bounds: bool  # task.within_bounds on every recorded sample
    max_tilt: float
    upright: bool  # max_tilt within RolloutConfig.max_tilt (always, for a task that needs no upright object)
    divergences: int  # MuJoCo divergence warnings over the whole execution
    num_samples: int
    bridged_chunks: int  # chunks whose start joints differed from the command in force (ramped)

    @property
    def accepted(self) -> bool:
        """What rollout_plan asks of a demo: samples, no divergence, in bounds, upright."""
        return self.num_samples > 0 and self.divergences == 0 and self.within_bounds and self.upright

    @property
    def success(self) -> bool:
        """The goal met by an accepted execution (as DemoResult.summary's "success")."""
        return self.reached_goal and self.accepted


class _KeepState:
    """A MujocoWorld whose `set_plan_state` leaves the world as it is, so that `execute_chunk`
    (open or closed loop) runs a chunk from wherever the previous one left the object, the arms,
    their velocities and the solver's warm start. Everything else is the world's own."""

    def __init__(self, world: MujocoWorld):
        self._world = world

    def set_plan_state(self, q: np.ndarray) -> None:
        pass

    def __getattr__(self, name):
        return getattr(self._world, name)


def execute_chunks_without_resets(
    task: Task,
    world: MujocoWorld,
    chunks: list[Chunk],
    q0: np.ndarray,
    cfg: RolloutConfig = RolloutConfig(),
    cm: ContactModel | None = None,
    regrasp: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    reset: bool = True,
) -> NoResetOutcome:
    """Put the world at planned configuration `q0` once (`reset` False: leave it where it is, q0
    giving only the command in force), then run `chunks` in sequence with no
    reset: each through `execute_chunk` (so open loop replays the planned command timeline and
    closed loop commands its contact steps from the executed state, exactly as in `rollout_plan`),
    starting from the state the previous chunk left.

    The command in force at a chunk's start is the previous chunk's last one. Where it differs from
    the chunk's planned start joints (never in greedy plans: a transit's last command is the next
    segment's planned start; possible where a contact segment follows another directly), the
    commands are first ramped from it to those joints at the contact speed (`v_contact`, at least
    `min_step`), so the position command never jumps; the executed joints themselves are never
    reset, whatever their lag.

    `regrasp(q_obj, joints)`: a transit alone in its chunk (the hand closing on a new grasp) closes
    instead on `regrasp(executed object pose, its planned last joints)`, the grasp made again for
    the object where MuJoCo left it (the roadmap's re-closed grasps), and the chunk's contact
    segment, if any, is then linearised from the executed state as always.
    """
    if cfg.execution == "closed-loop" and cm is None:
        cm = ContactModel(task.scene)
    n_o, dt = world.n_obj_q, task.data_dt
    q0 = np.asarray(q0, float)
    if reset:
        world.set_plan_state(q0)
    view = _KeepState(world)
    starts: list[np.ndarray] = []
    inside, tilt, diverged, samples, bridged = True, 0.0, 0, 0, 0
    command, final = q0[n_o:].copy(), q0[:n_o].copy()
    for chunk in chunks:
        q_plan = chunk.steps()[0][0]
        gap = float(np.max(np.abs(q_plan[n_o:] - command))) if len(command) else 0.0
        if gap > 1e-12:
            bridged += 1
            clear_divergences(world)
            n = max(1, int(np.ceil(max(cfg.min_step, gap / cfg.v_contact) / dt - 1e-9)))
            sampled = []
            for k in range(1, n + 1):
                sampled.append(world.plan_state()[:n_o])
                tilt = max(tilt, object_tilt(world))
                world.track(
                    command + (q_plan[n_o:] - command) * ((k - 1) / n), command + (q_plan[n_o:] - command) * (k / n), dt
                )
            poses = task.continue_trajectory(np.array(sampled), final)
            inside = inside and all(task.within_bounds(p) for p in poses)
            diverged += divergences(world)
            samples += n
            command = q_plan[n_o:].copy()
        starts.append(world.plan_state())
        if regrasp is not None and chunk.contact is None and chunk.transit is not None and len(chunk.transit.u):
            chunk = Chunk(None, _regrasped(chunk.transit, regrasp(starts[-1][:n_o], chunk.transit.u[-1]), n_o))
        # (a MujocoWorld view: everything but its reset)
        e = execute_chunk(view, chunk, dt, cfg, task, cm)  # type: ignore[arg-type]
        diverged += e.divergences
        samples += len(e)
        tilt = max(tilt, e.max_tilt)
        inside = inside and all(task.within_bounds(p) for p in e.object_pose)
        if len(e):
            command, final = np.array(e.action[-1], float), np.array(e.object_pose[-1], float)
    dp, dr = task.pose_errors(final)
    return NoResetOutcome(
        cfg.execution,
        final,
        world.plan_state(),
        tuple(starts),
        dp,
        dr,
        bool(task.is_success(final)),
        bool(inside),
        float(tilt),
        not task.upright or tilt <= cfg.max_tilt,
        int(diverged),
        int(samples),
        bridged,
    )


def _regrasped(tr: Segment, joints: np.ndarray, n_o: int) -> Segment:
    """The transit with its last waypoint (and every trailing one equal to it) moved to `joints`."""
    last = tr.u[-1]
    u, q = tr.u.copy(), tr.q.copy()
    for k in range(len(u) - 1, -1, -1):
        if not np.array_equal(u[k], last):
            break
        u[k] = joints
        q[k + 1, n_o:] = joints
    return Segment(tr.kind, q, u)


def execute_without_resets(
    task: Task,
    world: MujocoWorld,
    plan: Plan,
    cfg: RolloutConfig = RolloutConfig(),
    cm: ContactModel | None = None,
    regrasp: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
) -> NoResetOutcome:
    """Execute every chunk of `plan` once from `plan.q0` with no reset between chunks (closed loop
    uses `cm`, built if not given); see `execute_chunks_without_resets`."""
    return execute_chunks_without_resets(task, world, chunk_plan(plan), plan.q0, cfg, cm, regrasp)
