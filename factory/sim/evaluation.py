"""Closed-loop evaluation of a policy in the MuJoCo execution model, all episodes batched.

The policy is any function from observations to action chunks (`ActFn`): `trainer eval` passes
a local checkpoint's sampler, `policy-client` a policy server's answers, so both run the same
loop on the same start states and seeds, and this module needs no torch.

Each IiwaBimanual episode starts with the object uniform in the paper's 0.3 m x 0.6 m test region
around the goal (yaw 0) and the arms near their park pose; an AllegroHand-Easy or -Hard episode
with the open hand and the cube at a random canonical orientation at the palm's centre, and a
goal of its own drawn from the task (`initial_episodes`). The policy sees the last h_o states and the goal,
its action chunk is executed step by step (each command tracked for dt, as in data collection),
then it replans, until the episode ends. It ends as a success when the object meets the success
thresholds, and as a failure when the object leaves the task's pose bounds or (for a task whose
object must stay upright) tips further than the tilt limit the data's executions were held to
(`RolloutConfig.max_tilt`), or at the time limit: the same tests that reject a demo, so a cylinder
knocked over near the goal is no success. A failure that ran to the time limit is a timeout; the
metrics count the timeouts that had turned the object at least a quarter of the way
(`PARTLY_TURNED`), which more time might have finished.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from factory import se3
from factory.contact import ContactModel
from factory.errors import FactoryError
from factory.se3 import nearest_canonical
from factory.sim.demo import start_state
from factory.sim.mujoco_model import build_mujoco_world, object_tilt
from factory.sim.rollout import RolloutConfig
from factory.tasks import get_task

TEST_BOX = (0.3, 0.6)  # m, side lengths of the evaluation start region (x, y)
TIME_LIMIT = 300.0  # s per episode where a result does not say (the IiwaBimanual task's, Task.eval_time_limit)
PARTLY_TURNED = (
    0.75  # a timeout "partly turned" the object if it ended within this fraction of its initial orientation error
)
DATA_MAX_TILT = RolloutConfig().max_tilt  # rad: the limit the data generator accepts executions with
# How an episode ended (EvalResult.outcome).
SUCCESS, TIMEOUT, TIPPED_OVER, LEFT_BOUNDS = "success", "timeout", "tipped_over", "left_bounds"
# A free object (the AllegroHand's cube) outside its pose bounds has fallen off the hand.
DROPPED = "dropped"
# What an episode must do to count as a success; results cached under another rule (earlier code
# counted a tipped-over cylinder near the goal) are not this rule's (bench/learning_curve.py).
SUCCESS_RULE = "goal thresholds met, upright within the tilt limit, never outside the pose bounds"


@dataclass(frozen=True)
class EvalResult:
    success: np.ndarray  # (N,) bool
    position_error: np.ndarray  # (N,) m
    orientation_error: np.ndarray  # (N,) rad
    trajectories: list  # per episode: (T, S) executed states
    chunk_ms: float  # mean inference time of one batched action chunk
    dt: float = 0.1
    initial_orientation_error: np.ndarray | None = None  # (N,) rad
    time_limit: float = TIME_LIMIT
    outcome: np.ndarray | None = None  # (N,) str: SUCCESS, TIMEOUT, TIPPED_OVER or LEFT_BOUNDS
    max_tilt: np.ndarray | None = None  # (N,) rad, the object's largest tilt during the episode
    tilt_limit: float | None = None  # rad, the tilt beyond which an episode failed (None: not judged)
    pose_size: int = 3  # numbers of the object pose at the start of each state
    switch_step: np.ndarray | None = None  # (N,) hybrid: the step the main policy handed over at (-1: never)
    goals: np.ndarray | None = None  # (N, pose_size) each episode's goal

    def metrics(self) -> dict:
        def ms(x):
            return (float(np.mean(x)), float(np.std(x))) if len(x) else (None, None)

        ok = self.success
        pm, ps = ms(self.position_error)
        om, os_ = ms(self.orientation_error)
        spm, sps = ms(self.position_error[ok])
        som, sos = ms(self.orientation_error[ok])
        durations = np.array([(len(s) - 1) * self.dt for s in self.trajectories])
        if self.outcome is None:  # a result without outcomes: a failure that ran the whole limit timed out
            timeout = ~ok & (durations >= self.time_limit - 1e-6)
        else:
            timeout = self.outcome == TIMEOUT
        tipped = self.outcome == TIPPED_OVER if self.outcome is not None else np.zeros(len(ok), bool)
        left = self.outcome == LEFT_BOUNDS if self.outcome is not None else np.zeros(len(ok), bool)
        dropped = self.outcome == DROPPED if self.outcome is not None else np.zeros(len(ok), bool)
        o0 = self.orientation_error if self.initial_orientation_error is None else self.initial_orientation_error
        partly = timeout & (self.orientation_error <= PARTLY_TURNED * o0)
        return {
            "episodes": int(len(ok)),
            "success_rate": float(np.mean(ok)) if len(ok) else 0.0,
            "failures": int(np.count_nonzero(~ok)),
            "timeouts": int(np.count_nonzero(timeout)),
            "timeouts_partly_turned": int(np.count_nonzero(partly)),
            "tipped_over": int(np.count_nonzero(tipped)),
            "left_bounds": int(np.count_nonzero(left)),
            **({"dropped": int(np.count_nonzero(dropped))} if self.pose_size == 7 else {}),
            **({"switched": int(np.count_nonzero(self.switch_step >= 0))} if self.switch_step is not None else {}),
            "tilt_rad_max": float(np.max(self.max_tilt)) if self.max_tilt is not None and len(ok) else None,
            "tilt_limit_rad": self.tilt_limit,
            "position_error_mean": pm,
            "position_error_std": ps,
            "orientation_error_mean": om,
            "orientation_error_std": os_,
            "success_position_error_mean": spm,
            "success_position_error_std": sps,
            "success_orientation_error_mean": som,
            "success_orientation_error_std": sos,
            "yaw_sign_changes_mean": float(
                np.mean([yaw_sign_changes(s, self.dt, pose_size=self.pose_size) for s in self.trajectories])
            ),
            "duration_s_mean": float(np.mean(durations)),
            "success_duration_s_mean": float(np.mean(durations[ok])) if ok.any() else None,
            "chunk_ms": round(self.chunk_ms, 2),
        }


def format_metrics(m: dict) -> str:
    """The paper's table row in words: success rate, errors over all and over successful episodes."""

    def f(a, b):
        return "-" if a is None else f"{a:.3f} ± {b:.3f}"

    return "\n".join(
        [
            f"{m['episodes']} episodes, success rate {m['success_rate']:.1%}",
            f"  all:        position error {f(m['position_error_mean'], m['position_error_std'])} m, "
            f"orientation error {f(m['orientation_error_mean'], m['orientation_error_std'])} rad",
            f"  successful: position error {f(m['success_position_error_mean'], m['success_position_error_std'])} m, "
            f"orientation error {f(m['success_orientation_error_mean'], m['success_orientation_error_std'])} rad",
            f"  failures {m['failures']}: {m['timeouts']} ran to the time limit, {m['timeouts_partly_turned']} of them with "
            f"the object at least a quarter turned; "
            + (
                f"{m['dropped']} dropped the cube"
                if "dropped" in m
                else f"{m.get('tipped_over', 0)} tipped the object over, "
                f"{m.get('left_bounds', 0)} pushed it out of the pose bounds"
            )
            + (f"; {m['switched']} switched to the adjustment policy" if "switched" in m else ""),
            f"  mean duration {m['duration_s_mean']:.1f} s, yaw-velocity sign changes per episode "
            f"{m['yaw_sign_changes_mean']:.1f}, {m['chunk_ms']:.0f} ms per batched chunk",
        ]
    )


def yaw_sign_changes(states: np.ndarray, dt: float, dead_band: float = 0.05, pose_size: int = 3) -> int:
    """Chattering: how often the object's yaw velocity flips sign (ignoring |w| < dead_band rad/s)."""
    yaw = states[:, 2] if pose_size == 3 else np.unwrap([se3.yaw(p) for p in np.asarray(states, float)[:, :7]])
    w = np.diff(yaw) / dt
    s = np.sign(w[np.abs(w) >= dead_band])
    return int(np.count_nonzero(s[1:] != s[:-1]))


def initial_states(task, n: int, seed: int) -> np.ndarray:
    """n start configurations [object, robots] drawn from `seed` (the same for every checkpoint)."""
    return initial_episodes(task, n, seed)[0]


def initial_episodes(task, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n start configurations [object, robots] and goals drawn from `seed` (the same for every
    checkpoint).

    A task that draws each demo's goal (AllegroHand-Easy and -Hard) is evaluated as the paper
    does: the open hand, the cube face-down at a uniformly random canonical orientation at the
    palm's centre (within the task's 1 cm initial box), the goal from the task's own sampler,
    drawn again while the start already meets it.
    Other tasks keep their fixed goal; a planar task starts in the test region (TEST_BOX)."""
    rng = np.random.default_rng(seed)
    if getattr(task, "goal_sampler", None) is None:
        cm = ContactModel(task.scene)
        box = TEST_BOX if task.pose_size == 3 else None
        q0 = np.array([start_state(cm, task, rng, box=box) for _ in range(n)])
        return q0, np.tile(task.goal, (n, 1))
    starts, goals = [], []
    for _ in range(n):
        canon = se3.canonical_rotations()
        r = canon[int(rng.integers(len(canon)))]
        pos = np.array(task.init_pose[:3], float)
        pos[:2] += (rng.random(2) - 0.5) * task.init_size
        start = se3.resting_pose(pos, r, task.half_sizes)
        goal = task.sample_goal(rng)
        # A goal the start already meets (the same canonical orientation, the yaw within the
        # threshold: about 2 % of Easy draws) would count as a success at 0 s: draw again.
        while task.is_success(start, goal):
            goal = task.sample_goal(rng)
        starts.append(np.concatenate([start, task.park]))
        goals.append(goal)
    return np.array(starts), np.array(goals)


def task_goals(task, n: int, goals=None) -> np.ndarray:
    """(n, pose_size) goals: the given ones (one for all, or one each), else the task's goal."""
    g = np.asarray(task.goal if goals is None else goals, np.float64)
    return np.tile(g, (n, 1)) if g.ndim == 1 else g


def chunk_seed(seed: int, chunk: int, stream: int = 0) -> int:
    """The sampler seed of the chunk-th policy call of an evaluation (the same local or remote);
    stream 1 is the adjustment policy's of a hybrid evaluation."""
    key = [seed, chunk] if stream == 0 else [seed, chunk, stream]
    return int(np.random.SeedSequence(key).generate_state(1)[0])


# (obs (B, h_o, S), goal (B, P), seed, init (B, h_a, A) or None) -> actions (B, h_a, A); P the
# task's pose size, goals absolute
ActFn = Callable[[np.ndarray, np.ndarray, int, "np.ndarray | None"], np.ndarray]


class BadEvalConfig(FactoryError, ValueError):
    """Evaluation settings a policy cannot run."""


@dataclass(frozen=True)
class EvalConfig:
    """How the policy is run: episode time limit, actions executed per chunk, warm start."""

    time_limit: float | None = None  # s; None: the task's (Task.eval_time_limit)
    execute: int | None = None  # actions executed before replanning (default: the policy's execute horizon)
    # start each chunk's denoising from the unexecuted rest of the previous one; None: the policy's
    # own (trainer/evaluate.py), off for a loop that knows none
    warm_start: bool | None = None
    # rad: tilt beyond which an upright task's episode fails; None: the data generator's default
    # (`trainer eval` passes the limit its checkpoint's dataset recorded).
    max_tilt: float | None = None
    # Temporal ensembling: the first h_a - execute actions of a new chunk are blended with the
    # previous chunk's unexecuted rest, weight `ensemble` on the old at the first action falling
    # linearly to 0 at the end of the overlap (`ensemble_chunk`). 0: off; None: the policy's own
    # (its preset's, trainer/evaluate.py), off for a loop that knows none.
    ensemble: float | None = None

    def __post_init__(self):
        if self.time_limit is not None and not 0 < self.time_limit <= 3600:
            raise BadEvalConfig(f"time_limit must be in (0, 3600] s, got {self.time_limit}")
        if self.max_tilt is not None and not self.max_tilt > 0:
            raise BadEvalConfig(f"max_tilt must be positive, got {self.max_tilt}")
        if self.execute is not None and self.execute < 1:
            raise BadEvalConfig(f"execute must be at least 1, got {self.execute}")
        if self.ensemble is not None and not 0 <= self.ensemble < 1:
            raise BadEvalConfig(f"ensemble must be in [0, 1), got {self.ensemble}")


def check_rollout(cfg: EvalConfig, h_a: int, execute_default: int) -> int:
    """The number of actions executed per chunk; refuses settings the policy cannot run."""
    execute = cfg.execute or execute_default
    if not 1 <= execute <= h_a:
        raise BadEvalConfig(f"execute must be in [1, {h_a}] (the policy's h_a), got {execute}")
    if cfg.warm_start and execute == h_a:
        raise BadEvalConfig(
            f"warm start needs an unexecuted rest of the chunk: execute ({execute}) must be below h_a ({h_a})"
        )
    if cfg.ensemble and execute == h_a:
        raise BadEvalConfig(f"ensembling needs chunks that overlap: execute ({execute}) must be below h_a ({h_a})")
    return execute


def ensemble_chunk(new: np.ndarray, previous: np.ndarray, execute: int, weight: float) -> np.ndarray:
    """`new` (h_a, A) with its first h_a - execute actions blended with the unexecuted rest of
    `previous` (the same time steps): weight `weight` on the old at the first, falling linearly
    to 0 after the overlap, so a chunk that changes its mind does so gradually."""
    rest = previous[execute:]
    m = len(rest)
    w = (weight * (1.0 - np.arange(m) / m))[:, None]
    out = np.array(new, copy=True)
    out[:m] = w * rest + (1.0 - w) * new[:m]
    return out


def warm_start_init(chunk: np.ndarray, execute: int) -> np.ndarray:
    """The next chunk's starting guess: the unexecuted rest of `chunk` (h_a, A), continued for
    `execute` steps at its last velocity (holding the last command would pull toward a stall)."""
    rest = chunk[execute:]
    v = rest[-1] - rest[-2] if len(rest) > 1 else chunk[-1] - chunk[-2]
    return np.concatenate([rest, rest[-1] + v * np.arange(1, execute + 1)[:, None]]).astype(np.float32)


@dataclass(frozen=True)
class Actor:
    """One policy as the loop drives it: its chunk function and horizons."""

    act: ActFn
    h_o: int
    h_a: int
    execute: int  # actions executed before replanning


@dataclass(frozen=True)
class HybridConfig:
    """The paper's hybrid AllegroHand policy: run the main policy until the cube has rested at the
    canonical orientation nearest the goal (within `tolerance` for `settle_time`), then open the
    hand over `open_time`, forget the observation history and run the adjustment policy to the
    true goal."""

    tolerance: float = 0.3  # rad: how near the nearest canonical orientation counts as there
    settle_time: float = 0.5  # s the cube must stay there
    open_time: float = 1.0  # s over which the fingers move back to the open hand

    def __post_init__(self):
        if not 0 < self.tolerance < np.pi:
            raise BadEvalConfig(f"hybrid tolerance must be in (0, pi) rad, got {self.tolerance}")
        if not self.settle_time >= 0 or not self.open_time >= 0:
            raise BadEvalConfig("hybrid settle_time and open_time must be non-negative")


def switch_target(task, goal) -> np.ndarray:
    """The unit quaternion of the canonical orientation nearest the goal's (a cube's task only)."""
    if task.pose_size != 7:
        raise BadEvalConfig(
            f"a hybrid policy switches at a cube's canonical orientations: task {task.name} has a planar object"
        )
    return nearest_canonical(Rotation.from_quat(np.asarray(goal, float)[3:7])).as_quat()


def at_switch(pose, target: np.ndarray, tolerance: float) -> bool:
    """Whether the cube's orientation lies within `tolerance` rad of the switch target."""
    q = np.asarray(pose, float)[3:7]
    c = float(np.clip(abs(float(q @ target)) / float(np.linalg.norm(q)), 0.0, 1.0))
    return bool(2.0 * np.arccos(c) <= tolerance)


def rollout(
    act: ActFn,
    task_name: str,
    dt: float,
    h_o: int,
    h_a: int,
    episodes: int,
    seed: int,
    cfg: EvalConfig = EvalConfig(),
    starts=None,
    execute_default: int | None = None,
    goals=None,
    adjust: Actor | None = None,
    hybrid: HybridConfig | None = None,
) -> EvalResult:
    """Run `episodes` closed-loop episodes; `act` is called once per chunk for every episode still running.

    An episode ends at its first state that `episode_end` judges final (the goal reached upright,
    the object tipped over or out of the pose bounds) or at the time limit; only the first is a
    success. Both `trainer eval` and the policy client drive this loop, so a local policy and a
    served one see exactly the same calls. Starts and goals are the task's evaluation episodes
    (`initial_episodes`) unless given. With `adjust` (and `hybrid`'s switch rule) an episode runs
    the main policy until the switch, then the adjustment policy (HybridConfig)."""
    task = get_task(task_name)
    max_tilt = DATA_MAX_TILT if cfg.max_tilt is None else cfg.max_tilt
    if starts is None:
        q0, goal = initial_episodes(task, episodes, seed)
        if goals is not None:
            goal = task_goals(task, episodes, goals)
    else:
        q0, goal = np.asarray(starts), task_goals(task, episodes, goals)
    goal = np.asarray(goal, np.float64)
    n_p = task.pose_size
    worlds = [build_mujoco_world(task.scene) for _ in range(episodes)]
    n_o = worlds[0].n_obj_q
    for w, q in zip(worlds, q0):
        w.set_plan_state(q)
    states = [[_observe(w, task, q)] for w, q in zip(worlds, q0)]
    prev = [q[n_o:].copy() for q in q0]
    tilt = np.array([object_tilt(w) for w in worlds])
    ends = [episode_end(task, s[0][:n_p], t, max_tilt, g) for s, t, g in zip(states, tilt, goal)]
    running = np.array([e is None for e in ends])
    outcome = np.array([e or TIMEOUT for e in ends], object)  # an episode still running at the limit timed out
    time_limit = cfg.time_limit or task.eval_time_limit
    steps = int(round(time_limit / dt))
    main = Actor(act, h_o, h_a, check_rollout(cfg, h_a, execute_default or h_a))
    if adjust is not None:
        hybrid = hybrid or HybridConfig()
        check_rollout(replace(cfg, execute=None), adjust.h_a, adjust.execute)
    initial_error = np.array([task.pose_errors(s[0][:n_p], g)[1] for s, g in zip(states, goal)])
    # Per episode: its phase (0 main, 1 opening the hand, 2 adjusting), the actions it has still
    # to execute, where its observation history starts, the chunk it last planned, and how long
    # the cube has been at the switch target.
    phase = np.zeros(episodes, np.int64)
    queue: list[list[np.ndarray]] = [[] for _ in range(episodes)]
    history = np.zeros(episodes, np.int64)
    last_chunk: list[dict[int, np.ndarray]] = [{}, {}]
    settled = np.zeros(episodes, np.int64)
    switch_at = np.full(episodes, -1, np.int64)
    targets = [switch_target(task, g) for g in goal] if adjust is not None else None
    park = np.asarray(task.park, np.float64) if task.park is not None else None
    calls = [0, 0]
    chunk_times: list[float] = []
    for t in range(steps):
        if not running.any():
            break
        for p, actor in ((0, main), (2, adjust)):
            need = [i for i in np.flatnonzero(running & (phase == p)).tolist() if not queue[i]]
            if not need or actor is None:
                continue
            k = 0 if p == 0 else 1
            chunk = _plan(actor, cfg, task, states, history, goal, need, seed, calls[k], k, last_chunk[k], chunk_times)
            calls[k] += 1
            for j, i in enumerate(need):
                last_chunk[k][i] = chunk[j]
                queue[i] = list(chunk[j, : min(actor.execute, steps - t)])
        for i in np.flatnonzero(running).tolist():
            cmd = queue[i].pop(0).astype(np.float64)
            worlds[i].track(prev[i], cmd, dt)
            prev[i] = cmd
            states[i].append(_observe(worlds[i], task, states[i][-1]))
            tilt[i] = max(tilt[i], object_tilt(worlds[i]))
            end = episode_end(task, states[i][-1][:n_p], tilt[i], max_tilt, goal[i])
            if end:
                outcome[i], running[i] = end, False
                continue
            if targets is not None and hybrid is not None and park is not None:
                if phase[i] == 0:
                    settled[i] = settled[i] + 1 if at_switch(states[i][-1], targets[i], hybrid.tolerance) else 0
                    if settled[i] * dt >= hybrid.settle_time - 1e-9:
                        phase[i], switch_at[i] = 1, len(states[i]) - 1
                        n_open = max(1, int(round(hybrid.open_time / dt)))
                        a = np.linspace(0.0, 1.0, n_open + 1)[1:, None]
                        queue[i] = list(((1 - a) * prev[i] + a * park).astype(np.float32))
                elif phase[i] == 1 and not queue[i]:
                    phase[i], history[i] = 2, len(states[i]) - 1  # the adjustment policy sees only what follows
    final = np.array([s[-1][:n_p] for s in states])
    errs = np.array([task.pose_errors(p, g) for p, g in zip(final, goal)])
    return EvalResult(
        outcome == SUCCESS,
        errs[:, 0],
        errs[:, 1],
        [np.array(s) for s in states],
        float(np.mean(chunk_times)) if chunk_times else 0.0,
        dt,
        initial_error,
        time_limit,
        outcome.astype(str),
        tilt,
        max_tilt if task.upright else None,
        pose_size=n_p,
        switch_step=switch_at if adjust is not None else None,
        goals=goal,
    )


def _plan(actor: Actor, cfg: EvalConfig, task, states, history, goal, live, seed, call, stream, last, times):
    """One batched chunk of `actor` for the episodes `live` (warm start and ensembling as configured)."""
    h_o = actor.h_o

    def window(i):
        s = states[i][history[i] :]
        return [s[max(0, len(s) - h_o + j)] for j in range(h_o)]

    obs = np.array([window(i) for i in live], np.float32)
    init = None
    if cfg.warm_start and all(i in last for i in live):
        init = np.array([warm_start_init(last[i], actor.execute) for i in live], np.float32)
    t0 = time.perf_counter()
    actions = actor.act(obs, goal[live].astype(np.float32), chunk_seed(seed, call, stream), init)
    times.append((time.perf_counter() - t0) * 1e3)
    if cfg.ensemble:
        actions = np.array(
            [
                ensemble_chunk(actions[j], last[i], actor.execute, cfg.ensemble) if i in last else actions[j]
                for j, i in enumerate(live)
            ]
        )
    return actions


def episode_end(task, pose, max_tilt_so_far: float, max_tilt: float = DATA_MAX_TILT, goal=None) -> str | None:
    """How an episode whose object is now at `pose`, having tilted at most `max_tilt_so_far` rad,
    ends: LEFT_BOUNDS, TIPPED_OVER (tasks whose object must stay upright), SUCCESS, or None (not
    yet). The bounds and tilt are the tests a demo's execution must pass (factory/sim/rollout.py), so
    the policy is held to what its data was. A free object out of its bounds has been DROPPED."""
    if not task.within_bounds(pose):
        return LEFT_BOUNDS if task.upright else DROPPED
    if task.upright and max_tilt_so_far > max_tilt:
        return TIPPED_OVER
    if task.is_success(pose, goal):
        return SUCCESS
    return None


def _observe(world, task, prev) -> np.ndarray:
    """[object pose, joints], the pose continued from the previous state's as the recorded data
    is (yaw unwrapped; a quaternion on the previous one's side)."""
    q = world.plan_state().astype(np.float64)
    n = task.pose_size
    q[:n] = task.continue_pose(q[:n], np.asarray(prev, np.float64)[:n])
    return q.astype(np.float32)


STALL_RULE = (
    "each failed episode's state where its distance to the goal (Task.progress_distance) was "
    "smallest, the first time it was: where the policy stopped making progress, before it stalled "
    "or diverged (the start itself if it never improved on it)"
)


def stall_states(result: EvalResult, task) -> tuple[np.ndarray, np.ndarray]:
    """The states the planner should demonstrate from (STALL_RULE): (states (K, S), the episode
    of each), one per failed episode, in episode order; joints clipped into their limits (the
    simulator can overshoot them by a hair), and states whose object left the pose bounds
    skipped (there is nothing to demonstrate from them)."""
    lower, upper = task.scene.joint_limits()
    n = task.pose_size
    goals = task_goals(task, len(result.success), result.goals)
    out, which = [], []
    for i, states in enumerate(result.trajectories):
        if result.success[i]:
            continue
        t_goal = replace(task, goal=goals[i])
        d = np.array([t_goal.progress_distance(s[:n]) for s in states])
        t = int(np.argmin(d))  # the first time the minimum was reached
        s = np.array(states[t], np.float64)
        if not task.within_bounds(s[:n]):
            continue
        s[n:] = np.clip(s[n:], lower, upper)
        out.append(s)
        which.append(i)
    return np.array(out).reshape(-1, n + len(lower)), np.array(which, np.int64)


def write_stall_states(path, result: EvalResult, task, about: dict) -> int:
    """Write an evaluation's stall states (STALL_RULE) as {"starts": [...], "episodes": [...],
    "rule": ..., **about}: the file `factory generate --starts` reads. Returns how many."""
    from pathlib import Path

    from factory.fsio import atomic_write_json

    states, which = stall_states(result, task)
    doc = {**about, "task": task.name, "rule": STALL_RULE, "episodes": which.tolist(), "starts": states.tolist()}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, doc)
    return len(states)
