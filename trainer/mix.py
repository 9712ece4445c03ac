"""Training on several dataset versions at once, each drawn with a stated weight.

`trainer --dataset v5 --dataset v6 --mix 1:5` trains on both versions: each training window comes
from v5 with probability 1/6 and from v6 with 5/6, whatever their sizes (the paper's unified
AllegroHand baseline weights the adjustment set 5:1 by count). Without `--mix` the windows of all
versions are pooled, each window equally likely. The versions must hold the same task (the same
robot, pose layout, step and evaluation); the normaliser covers all of them; each version is split
into training and validation demos on its own; the checkpoint records every version with its
manifest hash, data identity and weight.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import numpy as np

from trainer.errors import BadTrainConfig

SEPARATOR = "+"  # "v5+v6": the run's dataset name (version names hold letters and digits only)


@dataclass(frozen=True)
class DataMix:
    """Versions trained together and their weights (None: pooled windows)."""

    versions: tuple[str, ...]
    weights: tuple[float, ...] | None = None

    def __post_init__(self):
        if not self.versions:
            raise BadTrainConfig("a data mix needs at least one dataset version")
        if len(set(self.versions)) != len(self.versions):
            raise BadTrainConfig(f"--dataset: a version is named twice in {', '.join(self.versions)}")
        if self.weights is not None:
            if len(self.weights) != len(self.versions):
                raise BadTrainConfig(
                    f"--mix has {len(self.weights)} weights for {len(self.versions)} --dataset versions"
                )
            if not all(w > 0 and np.isfinite(w) for w in self.weights):
                raise BadTrainConfig(f"--mix weights must be positive numbers, got {':'.join(map(str, self.weights))}")

    @property
    def name(self) -> str:
        """What the checkpoint records as its dataset: "v5" for one version, "v5+v6" for several."""
        return SEPARATOR.join(self.versions)

    @property
    def single(self) -> bool:
        return len(self.versions) == 1

    def probabilities(self, windows: list[int]) -> np.ndarray:
        """The chance that a window is drawn from each version, given their window counts."""
        w = np.asarray(windows if self.weights is None else self.weights, np.float64)
        return w / w.sum()

    def manifest_sha256(self, shas: list[str]) -> str:
        """What identifies the run's data for a resume: the version's manifest hash, or for several
        one hash of every version's name, manifest hash and weight."""
        if self.single:
            return shas[0]
        w = self.weights or (None,) * len(self.versions)
        return combined_sha256(
            [{"version": v, "manifest_sha256": h, "weight": x} for v, h, x in zip(self.versions, shas, w)]
        )

    @staticmethod
    def of(version: str | DataMix) -> DataMix:
        return version if isinstance(version, DataMix) else DataMix(tuple(version.split(SEPARATOR)))


def parse_mix(text: str | None, n: int) -> tuple[float, ...] | None:
    """ "1:5" -> (1.0, 5.0); None stays None (pooled windows)."""
    if text is None:
        return None
    try:
        weights = tuple(float(x) for x in text.split(":"))
    except ValueError:
        raise BadTrainConfig(f"--mix must be weights separated by ':' (for example 1:5), got {text!r}") from None
    if n < 2:
        raise BadTrainConfig("--mix weighs several --dataset versions: name two or more")
    return weights


def combined_sha256(parts: list[dict]) -> str:
    """One hash of several versions' manifest hashes and weights (what a resume must match)."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


class MixedSampler:
    """Windows of several WindowSamplers, the version of each window drawn by the mix's weights.

    `index` addresses the windows of all samplers in order (the first sampler's, then the
    second's): fixed validation windows stay fixed."""

    def __init__(self, samplers: list, probabilities: np.ndarray):
        self.samplers, self.p = samplers, np.asarray(probabilities, np.float64)
        self.features = samplers[0].features
        self.offsets = np.cumsum([0] + [s.num_windows for s in samplers])
        self.num_windows = int(self.offsets[-1])

    def draw(self, rng: np.random.Generator, batch: int) -> tuple[np.ndarray, np.ndarray]:
        """(version of each window, its index among that version's windows)."""
        which = rng.choice(len(self.samplers), size=batch, p=self.p)
        local = np.zeros(batch, np.int64)
        for v, s in enumerate(self.samplers):
            m = which == v
            local[m] = rng.integers(0, s.num_windows, int(m.sum()))
        return which, local

    def sample(self, rng: np.random.Generator, batch: int, index: np.ndarray | None = None, raw: bool = False):
        if index is None:
            which, local = self.draw(rng, batch)
        else:
            index = np.asarray(index)
            which = np.searchsorted(self.offsets[1:], index, side="right")
            local = index - self.offsets[which]
        parts: list[tuple[np.ndarray, tuple] | None] = [None] * len(self.samplers)
        for v, s in enumerate(self.samplers):
            m = np.flatnonzero(which == v)
            if len(m):
                parts[v] = (m, s.sample(rng, len(m), local[m], raw))
        first = next(p[1] for p in parts if p is not None)
        out = [np.empty((len(which),) + x.shape[1:], x.dtype) for x in first]
        for p in parts:
            if p is not None:
                for o, x in zip(out, p[1]):
                    o[p[0]] = x
        return tuple(out)
