"""Read one demo's trajectories out of a published version (the only route that reads chunk data)."""

from __future__ import annotations

import numpy as np

from factory.store import DatasetStore
from schemas.api import DemoTrajectories, Trajectory
from schemas.manifest import Manifest


def demo_span(g, demo: int) -> tuple[int, int, np.ndarray]:
    """First sample, end sample and episode indices of `demo`."""
    ends = g["meta/episode_ends"][:]
    idx = np.flatnonzero(g["meta/episode_demo"][:] == demo)
    start = int(ends[idx[0] - 1]) if idx[0] > 0 else 0
    return start, int(ends[idx[-1]]), idx


def demo_trajectories(store: DatasetStore, version: str, demo: int, manifest: Manifest) -> DemoTrajectories:
    g = store.open(version)
    a, b, idx = demo_span(g, demo)
    ends = (g["meta/episode_ends"][:][idx] - a).tolist()
    cend = (g["meta/episode_contact_end"][:][idx] - a).tolist()

    def traj(group: str) -> Trajectory:
        return Trajectory(
            **{
                k: np.round(g[f"{group}/{k}"][a:b].astype(float), 6).tolist()
                for k in ("object_pose", "robot_q", "action")
            },
            episode_ends=ends,
            episode_contact_end=cend,
        )

    return DemoTrajectories(
        version=version,
        demo=demo,
        seed=int(g["meta/demo_seed"][demo]),
        dt=manifest.dt,
        executed=traj("data"),
        planned=traj("plan"),
    )
