"""What the dashboard draws of a dataset, computed from its arrays: per-demo distance-to-goal
curves and example object paths. Written as the version's `views.json` (schemas.manifest.DatasetViews),
so the dataset's manifest carries no UI data."""

from __future__ import annotations

import numpy as np

from factory.data.entropy import demo_events
from factory.tasks import Task

CURVE_POINTS = 51  # samples of each demo's normalised distance-to-goal curve
MAX_CURVES = 500
EXAMPLES = 4  # demos whose executed and planned paths are kept (for top-view plots)
EXAMPLE_POINTS = 300


def _downsample(n: int, points: int) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(points, n)).round().astype(int))


def dataset_views(
    task: Task,
    data: dict[str, np.ndarray],
    meta: dict[str, np.ndarray],
    plan: dict[str, np.ndarray],
    attempts: list[int],
) -> dict:
    """For the first MAX_CURVES demos, the normalised distance to goal against completion with its
    regrasps; for the first EXAMPLES demos, the executed and planned object paths. `attempts` gives
    each published demo's attempt number."""
    curves, examples = [], []
    pose = data["object_pose"].astype(np.float64)
    ppose = plan["object_pose"].astype(np.float64)
    for i, d in enumerate(demo_events(meta["episode_ends"], meta["episode_demo"], meta["episode_contact_end"])):
        n = d.end - d.start
        if i < MAX_CURVES:
            t = _downsample(n, CURVE_POINTS)
            dist = np.array([task.progress_distance(p) for p in pose[d.start : d.end][t]])
            d0 = dist[0] if dist[0] > 0 else 1.0
            curves.append(
                {
                    "demo": i,
                    "attempt": int(attempts[i]),
                    "completion": [round(float(x / max(n - 1, 1)), 4) for x in t],
                    "distance": [round(float(x / d0), 4) for x in dist],
                    "regrasps": [round((r - d.start) / n, 4) for r in d.regrasps],
                }
            )
        if i < EXAMPLES:
            t = _downsample(n, EXAMPLE_POINTS)
            examples.append(
                {
                    "demo": i,
                    # Top views: (x, y, yaw) whatever the object's pose space.
                    "executed": np.round(task.planar(pose[d.start : d.end])[t], 4).tolist(),
                    "planned": np.round(task.planar(ppose[d.start : d.end])[t], 4).tolist(),
                    "segment_starts": [round((a - d.start) / n, 4) for a, _ in d.segments],
                }
            )
    return {"curves": curves, "examples": examples}
