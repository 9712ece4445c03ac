"""The paper's entropy measures of a dataset: velocity direction per xy cell, progress per contact
segment, and regrasp timing.

Everything is computed from mergeable counts, so shards can be summarised independently and the
committer only adds their counts up. Entropies use log base B (the number of classes), so every
value lies in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LINEAR_BINS = 16  # direction sectors of the xy displacement
ANGULAR_BINS = 3  # clockwise, no rotation, counter-clockwise
MIN_DISPLACEMENT = 1e-3  # m: shorter xy displacements have no direction
YAW_DEADBAND = 0.05  # rad: |dyaw| at most this counts as "no rotation"
MIN_CELL_SAMPLES = 5  # cells with fewer samples have no entropy value
REGRASP_INTERVALS = 25
# Fixed progress bins (units of D: metres plus 0.2 x radians) so histograms of different
# datasets are comparable; values beyond the outer edges fall into the outer bins.
PROGRESS_EDGES = np.round(np.linspace(-0.5, 0.5, 41), 6)


def shannon(counts: np.ndarray, base: int) -> np.ndarray:
    """H = -sum p log_base p over the last axis (0 where there are no counts)."""
    counts = np.asarray(counts, dtype=float)
    total = counts.sum(axis=-1, keepdims=True)
    p = np.divide(counts, total, out=np.zeros_like(counts), where=total > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(p > 0, p * np.log(p), 0.0)
    return -terms.sum(axis=-1) / np.log(base)


@dataclass(frozen=True)
class Grid:
    """The xy cells the velocity entropy is binned on: cell (i, j) spans origin + cell_size*[i, j]."""

    origin: tuple[float, float]
    cell_size: float
    shape: tuple[int, int]  # (cells along x, cells along y)

    @staticmethod
    def covering(lb, ub, cell_size: float = 0.05) -> Grid:
        """The cell-aligned grid that covers the box [lb, ub] (xy)."""
        lo = np.floor(np.asarray(lb[:2], float) / cell_size + 1e-9) * cell_size
        hi = np.ceil(np.asarray(ub[:2], float) / cell_size - 1e-9) * cell_size
        n = np.maximum(np.round((hi - lo) / cell_size).astype(int), 1)
        return Grid((round(float(lo[0]), 9), round(float(lo[1]), 9)), cell_size, (int(n[0]), int(n[1])))

    def cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell indices (i, j) of points and a mask of those inside the grid."""
        ij = np.floor((np.asarray(xy, float) - np.asarray(self.origin)) / self.cell_size).astype(int)
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < self.shape[0]) & (ij[:, 1] >= 0) & (ij[:, 1] < self.shape[1])
        return ij[:, 0], ij[:, 1], inside


def velocity_counts(pose: np.ndarray, h_a: int, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Direction counts per cell of one trajectory: linear (nx, ny, 16) and angular (nx, ny, 3).

    For every t with t + h_a < T, the displacement pose[t + h_a] - pose[t] is counted in the cell
    of pose[t]: its xy direction in one of 16 equal sectors (when at least 1 mm long), its yaw
    change as clockwise / none / counter-clockwise.
    """
    pose = np.asarray(pose, dtype=float)
    lin = np.zeros(grid.shape + (LINEAR_BINS,), dtype=np.int64)
    ang = np.zeros(grid.shape + (ANGULAR_BINS,), dtype=np.int64)
    if len(pose) <= h_a:
        return lin, ang
    d = pose[h_a:] - pose[:-h_a]
    i, j, inside = grid.cells(pose[:-h_a, :2])
    moved = inside & (np.hypot(d[:, 0], d[:, 1]) >= MIN_DISPLACEMENT)
    theta = np.arctan2(d[:, 1], d[:, 0]) % (2 * np.pi)
    sector = np.minimum((theta / (2 * np.pi / LINEAR_BINS)).astype(int), LINEAR_BINS - 1)
    np.add.at(lin, (i[moved], j[moved], sector[moved]), 1)
    rot = np.where(d[:, 2] > YAW_DEADBAND, 2, np.where(d[:, 2] < -YAW_DEADBAND, 0, 1))
    np.add.at(ang, (i[inside], j[inside], rot[inside]), 1)
    return lin, ang


def cell_entropy(counts: np.ndarray, base: int, min_samples: int = MIN_CELL_SAMPLES) -> np.ndarray:
    """Entropy per cell (NaN where a cell has fewer than `min_samples` samples)."""
    h = shannon(counts, base)
    return np.where(counts.sum(axis=-1) >= min_samples, h, np.nan)


def segment_progress(pose: np.ndarray, segments, distance) -> list[float]:
    """D(start) - D(end) of each contact segment, given as (start, end) sample indices."""
    return [float(distance(pose[a]) - distance(pose[b])) for a, b in segments]


def progress_histogram(values, edges: np.ndarray = PROGRESS_EDGES) -> dict:
    """Histogram of progress values on fixed edges, its entropy (base = bins) and the negative fraction."""
    v = np.clip(np.asarray(values, dtype=float), edges[0], edges[-1])
    counts, _ = np.histogram(v, bins=edges)
    n = len(v)
    return {
        "bin_edges": [float(e) for e in edges],
        "counts": [int(c) for c in counts],
        "entropy": float(shannon(counts, len(counts))) if n else None,
        "negative_fraction": float(np.mean(np.asarray(values) < 0)) if n else None,
    }


def regrasp_events(regrasp_times, length: int, intervals: int = REGRASP_INTERVALS) -> np.ndarray:
    """Which of `intervals` equal slices of normalised time [0, 1] hold a regrasp (bool (intervals,)).

    `regrasp_times` are sample indices into a trajectory of `length` samples; index t sits at
    normalised time t / length.
    """
    ev = np.zeros(intervals, dtype=bool)
    for t in regrasp_times:
        ev[min(int(intervals * t / max(length, 1)), intervals - 1)] = True
    return ev


def regrasp_entropy(event_counts: np.ndarray, num_demos: int) -> dict:
    """Per interval: p = fraction of demos with a regrasp there, and its binary entropy."""
    k = np.asarray(event_counts, dtype=float)
    p = k / num_demos if num_demos else np.zeros_like(k)
    h = shannon(np.stack([k, num_demos - k], axis=-1), 2)
    return {"p": [float(x) for x in p], "entropy": [float(x) for x in h], "mean": float(np.mean(h))}


def grid_report(counts: np.ndarray, base: int, grid: Grid) -> dict:
    """Grid of cell entropies (None where no value) with its origin, cell size and mean."""
    h = cell_entropy(counts, base)
    valid = ~np.isnan(h)
    return {
        "origin": list(grid.origin),
        "cell_size": grid.cell_size,
        "grid": [[None if np.isnan(x) else float(x) for x in row] for row in h],
        "mean": float(h[valid].mean()) if valid.any() else None,
        "cells_with_data": int(valid.sum()),
    }


@dataclass(frozen=True)
class DemoEvents:
    """Where one demo sits in the concatenated layout, its contact segments and its regrasps."""

    start: int
    end: int
    segments: tuple[tuple[int, int], ...]  # (first sample, contact end) of each contact segment
    regrasps: tuple[int, ...]  # absolute sample indices


def demo_events(episode_ends, episode_demo, episode_contact_end) -> list[DemoEvents]:
    """Each demo's span, contact segments and regrasps, in demo order.

    A contact segment runs from its chunk's first sample to the chunk's contact end; a regrasp
    happens where a chunk's contact segment hands over to collision-free motion and a later chunk
    of the same demo makes contact again (the approach from the start and the retreat after the
    last push are not regrasps).
    """
    ends = np.asarray(episode_ends, dtype=np.int64)
    starts = np.concatenate([[0], ends[:-1]])
    cend = np.asarray(episode_contact_end, dtype=np.int64)
    demo = np.asarray(episode_demo, dtype=np.int64)
    out = []
    for d in np.unique(demo):
        idx = np.flatnonzero(demo == d)
        has_contact = cend[idx] > starts[idx]
        segs = tuple((int(starts[e]), int(min(cend[e], ends[e] - 1))) for e in idx[has_contact])
        later: np.ndarray = np.cumsum(has_contact[::-1])[::-1] - has_contact  # contact chunks after each chunk
        regr = tuple(int(cend[e]) for k, e in enumerate(idx) if has_contact[k] and cend[e] < ends[e] and later[k] > 0)
        out.append(DemoEvents(int(starts[idx[0]]), int(ends[idx[-1]]), segs, regr))
    return out


def entropy_report(
    object_pose: np.ndarray,
    episode_ends: np.ndarray,
    episode_demo: np.ndarray,
    episode_contact_end: np.ndarray,
    distance,
    grid: Grid,
    h_a: int,
    planar=None,
) -> dict:
    """The three measures over every demo of a dataset in the published layout.

    A demo's trajectory is its chunks concatenated in order; segments and regrasps as in `demo_events`.
    `planar` maps a demo's object poses to (x, y, continuous yaw), what the velocity measures read
    (Task.planar; None: the poses are (x, y, yaw) already); `distance` reads the poses themselves.
    """
    pose = np.asarray(object_pose, dtype=float)
    lin = np.zeros(grid.shape + (LINEAR_BINS,), dtype=np.int64)
    ang = np.zeros(grid.shape + (ANGULAR_BINS,), dtype=np.int64)
    progress: list[float] = []
    events = np.zeros(REGRASP_INTERVALS, dtype=np.int64)
    demos = demo_events(episode_ends, episode_demo, episode_contact_end)
    for d in demos:
        span = pose[d.start : d.end]
        l_, a_ = velocity_counts(span if planar is None else planar(span), h_a, grid)
        lin += l_
        ang += a_
        progress += segment_progress(pose, d.segments, distance)
        events += regrasp_events([t - d.start for t in d.regrasps], d.end - d.start)
    return {
        "h_a": int(h_a),
        "velocity_linear": grid_report(lin, LINEAR_BINS, grid),
        "velocity_angular": grid_report(ang, ANGULAR_BINS, grid),
        "progress": {"values": [round(v, 6) for v in progress], **progress_histogram(progress)},
        "regrasp": regrasp_entropy(events, len(demos)),
    }


def demo_surprisal(
    object_pose: np.ndarray,
    episode_ends: np.ndarray,
    episode_demo: np.ndarray,
    episode_contact_end: np.ndarray,
    grid: Grid,
    h_a: int,
    planar=None,
) -> np.ndarray:
    """Each demo's own entropy contribution, in demo order: the mean surprisal -log_B p of its
    velocity samples under the per-cell direction histograms of all the demos given (linear,
    B = 16, and angular, B = 3, averaged; a demo without samples scores 0).

    Averaged over every sample of every demo, the surprisal is the sample-weighted mean of the
    cells' entropies, the quantity the velocity measures report per cell: a demo that moves the
    object the way the others do where they do scores low, one that pushes against the common
    direction scores high. `planar` as in `entropy_report`."""
    pose = np.asarray(object_pose, dtype=float)
    per_demo = []
    lin = np.zeros(grid.shape + (LINEAR_BINS,), dtype=np.int64)
    ang = np.zeros(grid.shape + (ANGULAR_BINS,), dtype=np.int64)
    for d in demo_events(episode_ends, episode_demo, episode_contact_end):
        span = pose[d.start : d.end]
        l_, a_ = velocity_counts(span if planar is None else planar(span), h_a, grid)
        per_demo.append((l_, a_))
        lin += l_
        ang += a_

    def neg_log(counts: np.ndarray, base: int) -> np.ndarray:
        total = counts.sum(axis=-1, keepdims=True)
        p = np.divide(counts, total, out=np.ones(counts.shape), where=counts > 0)
        return -np.log(p) / np.log(base)

    s_lin, s_ang = neg_log(lin, LINEAR_BINS), neg_log(ang, ANGULAR_BINS)
    out = np.zeros(len(per_demo))
    for k, (l_, a_) in enumerate(per_demo):
        parts = [float((c * s).sum() / c.sum()) for c, s in ((l_, s_lin), (a_, s_ang)) if c.sum()]
        out[k] = float(np.mean(parts)) if parts else 0.0
    return out
