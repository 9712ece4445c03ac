"""Closed-loop evaluation of a policy in the MuJoCo execution model, all episodes batched.

The policy is any function from observations to action chunks (`ActFn`): `trainer eval` passes
a local checkpoint's sampler, `policy-client` a policy server's answers, so both run the same
loop on the same start states and seeds, and this module needs no torch.

Each episode starts with the object uniform in the paper's 0.3 m x 0.6 m test region around the
goal (yaw 0) and the arms near their park pose; the policy sees the last h_o states and the goal,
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
from dataclasses import dataclass

import numpy as np

from factory.contact import ContactModel
from factory.demo import start_state
from factory.errors import FactoryError
from factory.mujoco_model import build_mujoco_world, object_tilt
from factory.rollout import RolloutConfig
from factory.se3 import unwrap_near
from factory.tasks import get_task

TEST_BOX = (0.3, 0.6)  # m, side lengths of the evaluation start region (x, y)
# s per episode: the greedy demos of the seed-31 dataset take 68 s (median) and 106 s (longest),
# from a start region wider than the test region: the limit leaves them more than 2.5 times that.
TIME_LIMIT = 300.0
PARTLY_TURNED = (
    0.75  # a timeout "partly turned" the object if it ended within this fraction of its initial orientation error
)
DATA_MAX_TILT = RolloutConfig().max_tilt  # rad: the limit the data generator accepts executions with
# How an episode ended (EvalResult.outcome).
SUCCESS, TIMEOUT, TIPPED_OVER, LEFT_BOUNDS = "success", "timeout", "tipped_over", "left_bounds"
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
            "yaw_sign_changes_mean": float(np.mean([yaw_sign_changes(s, self.dt) for s in self.trajectories])),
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
            f"the object at least a quarter turned; {m.get('tipped_over', 0)} tipped the object over, "
            f"{m.get('left_bounds', 0)} pushed it out of the pose bounds",
            f"  mean duration {m['duration_s_mean']:.1f} s, yaw-velocity sign changes per episode "
            f"{m['yaw_sign_changes_mean']:.1f}, {m['chunk_ms']:.0f} ms per batched chunk",
        ]
    )


def yaw_sign_changes(states: np.ndarray, dt: float, dead_band: float = 0.05) -> int:
    """Chattering: how often the object's yaw velocity flips sign (ignoring |w| < dead_band rad/s)."""
    w = np.diff(states[:, 2]) / dt
    s = np.sign(w[np.abs(w) >= dead_band])
    return int(np.count_nonzero(s[1:] != s[:-1]))


def initial_states(task, n: int, seed: int) -> np.ndarray:
    """n start configurations [object, robots] drawn from `seed` (the same for every checkpoint)."""
    cm = ContactModel(task.scene)
    rng = np.random.default_rng(seed)
    return np.array([start_state(cm, task, rng, box=TEST_BOX) for _ in range(n)])


def chunk_seed(seed: int, chunk: int) -> int:
    """The sampler seed of the chunk-th policy call of an evaluation (the same local or remote)."""
    return int(np.random.SeedSequence([seed, chunk]).generate_state(1)[0])


# (obs (B, h_o, S), goal (B, 3), seed, init (B, h_a, A) or None) -> actions (B, h_a, A)
ActFn = Callable[[np.ndarray, np.ndarray, int, "np.ndarray | None"], np.ndarray]


class BadEvalConfig(FactoryError, ValueError):
    """Evaluation settings a policy cannot run."""


@dataclass(frozen=True)
class EvalConfig:
    """How the policy is run: episode time limit, actions executed per chunk, warm start."""

    time_limit: float = TIME_LIMIT  # s
    execute: int | None = None  # actions executed before replanning (default: the policy's execute horizon)
    warm_start: bool = False  # start each chunk's denoising from the unexecuted rest of the previous one
    # rad: tilt beyond which an upright task's episode fails; None: the data generator's default
    # (`trainer eval` passes the limit its checkpoint's dataset recorded).
    max_tilt: float | None = None
    # Temporal ensembling: the first h_a - execute actions of a new chunk are blended with the
    # previous chunk's unexecuted rest, weight `ensemble` on the old at the first action falling
    # linearly to 0 at the end of the overlap (`ensemble_chunk`). 0: off.
    ensemble: float = 0.0

    def __post_init__(self):
        if not 0 < self.time_limit <= 3600:
            raise BadEvalConfig(f"time_limit must be in (0, 3600] s, got {self.time_limit}")
        if self.max_tilt is not None and not self.max_tilt > 0:
            raise BadEvalConfig(f"max_tilt must be positive, got {self.max_tilt}")
        if self.execute is not None and self.execute < 1:
            raise BadEvalConfig(f"execute must be at least 1, got {self.execute}")
        if not 0 <= self.ensemble < 1:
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
) -> EvalResult:
    """Run `episodes` closed-loop episodes; `act` is called once per chunk for every episode still running.

    An episode ends at its first state that `episode_end` judges final (the goal reached upright,
    the object tipped over or out of the pose bounds) or at the time limit; only the first is a
    success. Both `trainer eval` and the policy client drive this loop, so a local policy and a
    served one see exactly the same calls."""
    task = get_task(task_name)
    max_tilt = DATA_MAX_TILT if cfg.max_tilt is None else cfg.max_tilt
    q0 = initial_states(task, episodes, seed) if starts is None else np.asarray(starts)
    worlds = [build_mujoco_world(task.scene) for _ in range(episodes)]
    n_o = worlds[0].n_obj_q
    for w, q in zip(worlds, q0):
        w.set_plan_state(q)
    states = [[_observe(w, q[2])] for w, q in zip(worlds, q0)]
    prev = [q[n_o:].copy() for q in q0]
    goal = task.goal.astype(np.float32)
    tilt = np.array([object_tilt(w) for w in worlds])
    ends = [episode_end(task, s[0][:3], t, max_tilt) for s, t in zip(states, tilt)]
    running = np.array([e is None for e in ends])
    outcome = np.array([e or TIMEOUT for e in ends], object)  # an episode still running at the limit timed out
    steps = int(round(cfg.time_limit / dt))
    execute = check_rollout(cfg, h_a, execute_default or h_a)
    initial_error = np.array([task.pose_errors(s[0][:3])[1] for s in states])
    last_chunk: dict[int, np.ndarray] = {}
    chunk_times: list[float] = []
    t, chunk = 0, 0
    while t < steps and running.any():
        live = np.flatnonzero(running).tolist()
        obs = np.array([[states[i][max(0, len(states[i]) - h_o + j)] for j in range(h_o)] for i in live], np.float32)
        init = None
        if cfg.warm_start and last_chunk:
            init = np.array([warm_start_init(last_chunk[i], execute) for i in live], np.float32)
        t0 = time.perf_counter()
        actions = act(obs, np.tile(goal, (len(live), 1)), chunk_seed(seed, chunk), init)
        chunk_times.append((time.perf_counter() - t0) * 1e3)
        chunk += 1
        if cfg.ensemble and last_chunk:
            actions = np.array(
                [ensemble_chunk(actions[j], last_chunk[i], execute, cfg.ensemble) for j, i in enumerate(live)]
            )
        last_chunk = {i: actions[j] for j, i in enumerate(live)}
        for k in range(min(execute, steps - t)):
            for j, i in enumerate(live):
                if not running[i]:
                    continue
                cmd = actions[j, k].astype(np.float64)
                worlds[i].track(prev[i], cmd, dt)
                prev[i] = cmd
                states[i].append(_observe(worlds[i], states[i][-1][2]))
                tilt[i] = max(tilt[i], object_tilt(worlds[i]))
                end = episode_end(task, states[i][-1][:3], tilt[i], max_tilt)
                if end:
                    outcome[i], running[i] = end, False
            t += 1
    final = np.array([s[-1][:3] for s in states])
    errs = np.array([task.pose_errors(p) for p in final])
    return EvalResult(
        outcome == SUCCESS,
        errs[:, 0],
        errs[:, 1],
        [np.array(s) for s in states],
        float(np.mean(chunk_times)) if chunk_times else 0.0,
        dt,
        initial_error,
        cfg.time_limit,
        outcome.astype(str),
        tilt,
        max_tilt if task.upright else None,
    )


def episode_end(task, pose, max_tilt_so_far: float, max_tilt: float = DATA_MAX_TILT) -> str | None:
    """How an episode whose object is now at `pose`, having tilted at most `max_tilt_so_far` rad,
    ends: LEFT_BOUNDS, TIPPED_OVER (tasks whose object must stay upright), SUCCESS, or None (not
    yet). The bounds and tilt are the tests a demo's execution must pass (factory/rollout.py), so
    the policy is held to what its data was."""
    if not task.within_bounds(pose):
        return LEFT_BOUNDS
    if task.upright and max_tilt_so_far > max_tilt:
        return TIPPED_OVER
    if task.is_success(pose):
        return SUCCESS
    return None


def _observe(world, prev_yaw: float) -> np.ndarray:
    """[x, y, yaw, joints] with yaw unwrapped next to the previous yaw, as the recorded data is."""
    q = world.plan_state().astype(np.float64)
    q[2] = unwrap_near(q[2], prev_yaw)
    return q.astype(np.float32)
