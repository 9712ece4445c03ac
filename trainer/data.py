"""A published dataset in memory, its normalisation, and hindsight-relabelled training windows.

The state is [object pose (x, y, yaw), robot joints]; a window at step t of an episode holds the
observation history states[t-h_o+1 .. t], the actions actions[t .. t+h_a-1] and a goal, the object
pose at t + h_a + h_g with h_g drawn in [1, the rest of the episode] each time the window is drawn.
Indices past either end of the episode repeat its edge frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factory.store import Store, StoreError


class DatasetRefused(StoreError):
    """The version exists but fails verification."""


@dataclass(frozen=True)
class Episodes:
    """Arrays of every episode (one chunk each) concatenated along time."""

    states: np.ndarray  # (T, 3 + n_robot) float32
    actions: np.ndarray  # (T, n_robot) float32
    starts: np.ndarray  # (E,) int64
    ends: np.ndarray  # (E,) int64
    demo_last: np.ndarray | None = None  # (E,) last step of the episode's demo (its chunks are contiguous)

    @property
    def num_episodes(self) -> int:
        return len(self.ends)

    def subset(self, episodes: np.ndarray) -> "Episodes":
        """The given episodes only (arrays shared, index ranges kept)."""
        return Episodes(self.states, self.actions, self.starts[episodes], self.ends[episodes],
                        None if self.demo_last is None else self.demo_last[episodes])


def load_version(store: Store, version: str) -> tuple[Episodes, dict, str]:
    """Verify a version's hashes, then load its arrays; returns (episodes, manifest, manifest sha256)."""
    problems = store.verify(version)
    if problems:
        raise DatasetRefused(f"dataset {version} failed verification ({len(problems)} problems, first: {problems[0]})")
    g = store.open(version)
    states = np.concatenate([g["data/object_pose"][:], g["data/robot_q"][:]], axis=1).astype(np.float32)
    ends = g["meta/episode_ends"][:].astype(np.int64)
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    demo = g["meta/episode_demo"][:]
    last_of_demo = {d: e - 1 for d, e in zip(demo, ends)}  # chunks of a demo are stored in order
    demo_last = np.array([last_of_demo[d] for d in demo], np.int64)
    return Episodes(states, g["data/action"][:].astype(np.float32), starts, ends, demo_last), \
        store.manifest(version), store.manifest_sha256(version)


@dataclass(frozen=True)
class Normalizer:
    """Per-dimension affine map of each key to [-1, 1] from the dataset's min and max (for "delta",
    per offset and joint, shape (h_a, n_robot))."""

    lo: dict[str, np.ndarray]
    hi: dict[str, np.ndarray]

    @staticmethod
    def from_manifest(man: dict, delta: tuple[np.ndarray, np.ndarray] | None = None) -> "Normalizer":
        """State, goal and action ranges from the manifest; `delta` adds the range of action offsets."""
        f = man["fields"]
        pose, q, act = f["data/object_pose"], f["data/robot_q"], f["data/action"]
        lo = {"state": np.array(pose["min"] + q["min"]), "action": np.array(act["min"]), "goal": np.array(pose["min"])}
        hi = {"state": np.array(pose["max"] + q["max"]), "action": np.array(act["max"]), "goal": np.array(pose["max"])}
        if delta is not None:
            lo["delta"], hi["delta"] = delta
        return Normalizer({k: np.asarray(v, np.float32) for k, v in lo.items()},
                          {k: np.asarray(v, np.float32) for k, v in hi.items()})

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
    def from_dict(d: dict) -> "Normalizer":
        return Normalizer({k: np.array(v, np.float32) for k, v in d["lo"].items()},
                          {k: np.array(v, np.float32) for k, v in d["hi"].items()})


def delta_range(ep: Episodes, h_a: int) -> tuple[np.ndarray, np.ndarray]:
    """Min and max (h_a, n_robot) of actions[t+i] - joints[t] per offset i < h_a and joint, over every window.

    The policy predicts actions as offsets from the joints it last observed: a command is always
    close to the current joints, so absolute targets would make the network copy 14 numbers
    precisely through its conditioning, which it does badly. The range is per offset because the
    spread grows from hundredths of a radian at the next step to radians 6 s ahead; one range for
    all offsets would leave the next steps, the ones executed first, below the model's precision."""
    n_obj = ep.states.shape[1] - ep.actions.shape[1]
    t = np.concatenate([np.arange(s, e) for s, e in zip(ep.starts, ep.ends)])
    last = np.concatenate([np.full(e - s, e - 1) for s, e in zip(ep.starts, ep.ends)])
    q = ep.states[t, n_obj:]
    lo = np.empty((h_a, ep.actions.shape[1]), np.float32)
    hi = np.empty_like(lo)
    for i in range(h_a):
        d = ep.actions[np.minimum(t + i, last)] - q
        lo[i], hi[i] = d.min(0), d.max(0)
    return lo, hi


def split_episodes(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Train and validation episode indices (at least one of each when n > 1)."""
    rng = np.random.default_rng(seed)
    perm = rng.permutation(n)
    n_val = min(max(1, int(round(n * val_fraction))), n - 1) if n > 1 else 0
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


class WindowSampler:
    """Draws relabelled windows (obs history, action sequence, goal) with numpy indexing only.

    With probability `demo_goal_fraction` a window's goal is drawn from the rest of its whole demo
    instead of its chunk (observations and actions never leave the chunk). Within a chunk the
    object moves little (95 % of chunk goals are within 0.23 rad and 3.5 cm of the current pose in
    the greedy data), while the task's goal is up to pi rad and 0.35 m away: a policy that only
    saw chunk goals never saw a goal like the one it is asked to reach."""

    def __init__(self, episodes: Episodes, h_o: int, h_a: int, demo_goal_fraction: float = 0.0):
        self.ep, self.h_o, self.h_a = episodes, h_o, h_a
        self.demo_goal_fraction = demo_goal_fraction
        self._demo_last = episodes.ends - 1 if episodes.demo_last is None else episodes.demo_last
        lengths = episodes.ends - episodes.starts
        self._cum = np.cumsum(lengths)  # windows start at every step of every episode
        self.num_windows = int(self._cum[-1]) if len(lengths) else 0

    def sample(self, rng: np.random.Generator, batch: int, index: np.ndarray | None = None):
        """(obs (B, h_o, S), actions (B, h_a, A), goal (B, 3), step indices (B,)), unnormalised."""
        k = rng.integers(0, self.num_windows, batch) if index is None else np.asarray(index)
        e = np.searchsorted(self._cum, k, side="right")
        s, end = self.ep.starts[e], self.ep.ends[e]
        t = s + (k - np.concatenate([[0], self._cum[:-1]])[e])
        last = end - 1
        obs_i = np.clip(t[:, None] - (self.h_o - 1) + np.arange(self.h_o), s[:, None], last[:, None])
        act_i = np.clip(t[:, None] + np.arange(self.h_a), s[:, None], last[:, None])
        demo = rng.random(len(t)) < self.demo_goal_fraction
        last_g = np.where(demo, self._demo_last[e], last)
        rest = np.maximum(last_g - (t + self.h_a), 1)
        h_g = 1 + (rng.random(len(t)) * rest).astype(np.int64)  # uniform in [1, rest]
        goal_i = np.minimum(t + self.h_a + h_g, last_g)
        return self.ep.states[obs_i], self.ep.actions[act_i], self.ep.states[goal_i, :3], t
