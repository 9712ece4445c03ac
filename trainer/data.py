"""A published dataset in memory, its normalisation, and hindsight-relabelled training windows.

The state is [object pose, robot joints], the pose as the task stores it ((x, y, yaw) or
[x, y, z, quaternion]); what the network sees of poses is the layout's (trainer/pose_features.py). Chunks of a demo that continue one another
(the next chunk starts where the last one ended, within `RunTolerance`) are joined into one run:
execution resets each chunk to its planned start, and where that reset moved nothing the two
chunks are one continuous stretch of motion. A window at step t of a run holds the observation
history states[t-h_o+1 .. t] (the run's first frame repeated before its start), the actions
actions[t .. t+h_a-1], all inside the run, and a goal, the object pose at t + h_a + h_g with h_g
drawn uniformly in [1, last - t - h_a] each time (the paper's rule: the goal always lies after the
action window, in the same run). No window is padded: a run of fewer than h_a + 2 steps gives none.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factory.data.format import DatasetStore, StoreError
from schemas.manifest import Manifest, load_manifest
from trainer.errors import BadTrainConfig, TrainerError
from trainer.pose_features import PoseFeatures, for_pose_dim


class DatasetRefused(TrainerError, StoreError):
    """The version exists but fails verification."""


@dataclass(frozen=True)
class RunTolerance:
    """How far the start of a chunk may lie from the end of the previous chunk of its demo for the
    two to count as one run (the reset between them moved the object and robot by at most this)."""

    position: float = 0.01  # m
    yaw: float = 0.05  # rad: of yaw (planar) or the rotation angle (SE(3))
    joints: float = 0.05  # rad, largest joint

    def __post_init__(self):
        for name in ("position", "yaw", "joints"):
            if not getattr(self, name) >= 0:
                raise BadTrainConfig(f"RunTolerance.{name} must be non-negative, got {getattr(self, name)}")


@dataclass(frozen=True)
class Episodes:
    """Arrays of every episode (one chunk each) concatenated along time; the chunks of a demo are
    stored contiguously and in order."""

    states: np.ndarray  # (T, 3 + n_robot) float32
    actions: np.ndarray  # (T, n_robot) float32
    starts: np.ndarray  # (E,) int64
    ends: np.ndarray  # (E,) int64
    # (E,) demo index of each episode; left out, every episode is its own demo (set in __post_init__)
    demo: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self):
        if self.demo is None:
            object.__setattr__(self, "demo", np.arange(len(self.ends), dtype=np.int64))

    @property
    def num_episodes(self) -> int:
        return len(self.ends)

    def subset(self, episodes: np.ndarray) -> Episodes:
        """The given episodes only (arrays shared, index ranges kept)."""
        return Episodes(self.states, self.actions, self.starts[episodes], self.ends[episodes], self.demo[episodes])

    def demo_subset(self, demos: np.ndarray) -> Episodes:
        """The episodes of the given demo indices."""
        return self.subset(np.flatnonzero(np.isin(self.demo, demos)))

    @property
    def features(self) -> PoseFeatures:
        """The pose layout of these states (from the pose size)."""
        return for_pose_dim(self.states.shape[1] - self.actions.shape[1])

    def runs(self, tol: RunTolerance = RunTolerance()) -> tuple[np.ndarray, np.ndarray]:
        """(starts, ends) of the runs: consecutive chunks of one demo that continue without a reset."""
        features = self.features
        starts: list[int] = []
        ends: list[int] = []
        for i, (s, e) in enumerate(zip(self.starts, self.ends)):
            if (
                ends
                and ends[-1] == s
                and self.demo[i - 1] == self.demo[i]
                and features.continues(self.states[s - 1], self.states[s], tol)
            ):
                ends[-1] = e
            else:
                starts.append(s)
                ends.append(e)
        return np.array(starts, np.int64), np.array(ends, np.int64)


def load_version(store: DatasetStore, version: str) -> tuple[Episodes, Manifest, str]:
    """Verify a version's hashes, then load its arrays; returns (episodes, manifest, manifest sha256)."""
    manifest = load_manifest(store, version)  # refuses an unreadable format before any array is read
    try:
        for_pose_dim(len(manifest.goal))
    except ValueError as e:
        raise DatasetRefused(f"dataset {version} (task {manifest.task}): {e}") from None
    problems = store.verify(version)
    if problems:
        raise DatasetRefused(f"dataset {version} failed verification ({len(problems)} problems, first: {problems[0]})")
    g = store.open(version)
    states = np.concatenate([g["data/object_pose"][:], g["data/robot_q"][:]], axis=1).astype(np.float32)
    ends = g["meta/episode_ends"][:].astype(np.int64)
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    demo = g["meta/episode_demo"][:].astype(np.int64)
    return (
        Episodes(states, g["data/action"][:].astype(np.float32), starts, ends, demo),
        manifest,
        store.manifest_sha256(version),
    )


@dataclass(frozen=True)
class Normalizer:
    """Per-dimension affine map of each key to [-1, 1] from the dataset's min and max (for "delta",
    per offset and joint, shape (h_a, n_robot))."""

    lo: dict[str, np.ndarray]
    hi: dict[str, np.ndarray]

    @staticmethod
    def from_manifest(man: Manifest, delta: tuple[np.ndarray, np.ndarray] | None = None) -> Normalizer:
        """State, goal and action ranges from the manifest; `delta` adds the range of action offsets."""
        return Normalizer.from_manifests([man], delta)

    @staticmethod
    def from_manifests(mans: list[Manifest], delta: tuple[np.ndarray, np.ndarray] | None = None) -> Normalizer:
        """Ranges that cover every manifest's (the union of their boxes), in the network's
        features of the pose layout (trainer/pose_features.py)."""
        bounds = []
        for man in mans:
            f = man.fields
            pose, q, act = f["data/object_pose"], f["data/robot_q"], f["data/action"]
            if None in (pose.min, pose.max, q.min, q.max, act.min, act.max):
                raise DatasetRefused("the manifest has no ranges for data/object_pose, data/robot_q or data/action")
            bounds.append([np.array(x, np.float64) for x in (pose.min, pose.max, q.min, q.max, act.min, act.max)])
        b = [np.min([x[i] for x in bounds], 0) if i % 2 == 0 else np.max([x[i] for x in bounds], 0) for i in range(6)]
        s_lo, s_hi, g_lo, g_hi = for_pose_dim(len(b[0])).ranges(b[0], b[1], b[2], b[3])
        lo = {"state": s_lo, "action": b[4], "goal": g_lo}
        hi = {"state": s_hi, "action": b[5], "goal": g_hi}
        if delta is not None:
            lo["delta"], hi["delta"] = delta
        return Normalizer(
            {k: np.asarray(v, np.float32) for k, v in lo.items()}, {k: np.asarray(v, np.float32) for k, v in hi.items()}
        )

    def _scale(self, key):
        span = np.maximum(self.hi[key] - self.lo[key], 1e-4)  # a constant dimension maps to -1
        return span / 2.0, self.lo[key] + span / 2.0

    def normalize(self, key: str, x):
        half, mid = self._scale(key)
        return (x - mid) / half

    def unnormalize(self, key: str, x):
        half, mid = self._scale(key)
        return x * half + mid

    def to_dict(self) -> dict:
        return {"lo": {k: v.tolist() for k, v in self.lo.items()}, "hi": {k: v.tolist() for k, v in self.hi.items()}}

    @staticmethod
    def from_dict(d: dict) -> Normalizer:
        return Normalizer(
            {k: np.array(v, np.float32) for k, v in d["lo"].items()},
            {k: np.array(v, np.float32) for k, v in d["hi"].items()},
        )


def compand(z, power: float):
    """sign(z) |z|^power: normalised offsets into the space the network learns (power 1: unchanged)."""
    return z if power == 1.0 else np.sign(z) * np.abs(z) ** power


def expand(s, power: float):
    """The inverse of `compand`."""
    return s if power == 1.0 else np.sign(s) * np.abs(s) ** (1.0 / power)


def window_starts(run_starts: np.ndarray, run_ends: np.ndarray, h_a: int) -> np.ndarray:
    """Every step t at which a window fits its run: actions t .. t+h_a-1 and a goal after them."""
    return np.concatenate([np.arange(s, e - h_a - 1) for s, e in zip(run_starts, run_ends)] + [np.zeros(0, np.int64)])


def delta_range(ep: Episodes, h_a: int, tol: RunTolerance = RunTolerance()) -> tuple[np.ndarray, np.ndarray]:
    """Min and max (h_a, n_robot) of actions[t+i] - joints[t] per offset i < h_a and joint, over every window.

    The policy predicts actions as offsets from the joints it last observed: a command is always
    close to the current joints, so absolute targets would make the network copy 14 numbers
    precisely through its conditioning, which it does badly. The range is per offset because the
    spread grows from hundredths of a radian at the next step to radians 6 s ahead; one range for
    all offsets would leave the next steps, the ones executed first, below the model's precision."""
    n_obj = ep.states.shape[1] - ep.actions.shape[1]
    t = window_starts(*ep.runs(tol), h_a)
    if not len(t):
        raise BadTrainConfig(f"no run of the dataset is longer than h_a + 1 = {h_a + 1} steps: no training window fits")
    q = ep.states[t, n_obj:]
    lo = np.empty((h_a, ep.actions.shape[1]), np.float32)
    hi = np.empty_like(lo)
    for i in range(h_a):
        d = ep.actions[t + i] - q
        lo[i], hi[i] = d.min(0), d.max(0)
    return lo, hi


def split_demos(ep: Episodes, val_fraction: float, seed: int) -> tuple[Episodes, Episodes | None]:
    """Train and validation episodes split by whole demos (at least one of each when there are two
    demos or more), so no validation window neighbours a training window of the same demo."""
    demos = np.unique(ep.demo)
    n = len(demos)
    perm = np.random.default_rng(seed).permutation(demos)
    n_val = min(max(1, int(round(n * val_fraction))), n - 1) if n > 1 else 0
    return ep.demo_subset(perm[n_val:]), (ep.demo_subset(perm[:n_val]) if n_val else None)


class WindowSampler:
    """Draws relabelled windows (obs history, action sequence, goal) with numpy indexing only."""

    def __init__(self, episodes: Episodes, h_o: int, h_a: int, tol: RunTolerance = RunTolerance()):
        self.ep, self.h_o, self.h_a = episodes, h_o, h_a
        self.features = episodes.features
        self.pose_dim = self.features.pose_dim
        # The observed states as the network sees them, computed once (planar: the same array).
        self.obs_states = self.features.state_features(episodes.states)
        self.run_starts, self.run_ends = episodes.runs(tol)
        self.t = window_starts(self.run_starts, self.run_ends, h_a)
        self._run = np.searchsorted(self.run_ends, self.t, side="right")  # run of each window
        self.num_windows = len(self.t)

    def sample(self, rng: np.random.Generator, batch: int, index: np.ndarray | None = None, raw: bool = False):
        """(obs (B, h_o, S), actions (B, h_a, A), goal (B, G), step indices (B,)), unnormalised, in
        the layout's features (the goal seen from the last observed pose); `raw`: the stored
        states and the goal pose instead (what a Policy is given)."""
        k = rng.integers(0, self.num_windows, batch) if index is None else np.asarray(index)
        t, r = self.t[k], self._run[k]
        s, last = self.run_starts[r], self.run_ends[r] - 1
        obs_i = np.maximum(t[:, None] - (self.h_o - 1) + np.arange(self.h_o), s[:, None])
        act_i = t[:, None] + np.arange(self.h_a)
        rest = last - (t + self.h_a)  # >= 1 by construction of the windows
        h_g = 1 + (rng.random(len(t)) * rest).astype(np.int64)  # uniform in [1, rest]
        goal = self.ep.states[t + self.h_a + h_g, : self.pose_dim]
        if raw:
            return self.ep.states[obs_i], self.ep.actions[act_i], goal, t
        goal = self.features.goal_features(goal, self.ep.states[t, : self.pose_dim])
        return self.obs_states[obs_i], self.ep.actions[act_i], goal, t
