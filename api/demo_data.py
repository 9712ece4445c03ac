"""Read one demo's trajectories out of a published version (the only route that reads chunk data)."""

from __future__ import annotations

import numpy as np

from factory.data.format import BadDocument, DatasetStore, StoreError
from schemas.api import DemoTrajectories, Trajectory
from schemas.manifest import Manifest


def demo_span(g, demo: int) -> tuple[int, int, np.ndarray]:
    """First sample, end sample and episode indices of `demo`."""
    ends = g["meta/episode_ends"][:]
    idx = np.flatnonzero(g["meta/episode_demo"][:] == demo)
    if not len(idx):
        # Versions published before empty demos were rejected can hold one; verify reports it.
        raise BadDocument(f"demo {demo} has no episodes (its counts disagree with its arrays: run verify)")
    start = int(ends[idx[0] - 1]) if idx[0] > 0 else 0
    return start, int(ends[idx[-1]]), idx


def demo_clips(store: DatasetStore, version: str, demo: int):
    """A published demo as the renderer's clips: (executed, planned), with its chunks and goal."""
    from factory.sim.render import Clip

    g = store.open(version)
    n = int(g["meta/demo_seed"].shape[0])
    if not 0 <= demo < n:
        raise StoreError(f"--demo {demo}: {version} has {n} demos (0 to {n - 1})")
    a, b, idx = demo_span(g, demo)
    ends = tuple(int(x) for x in g["meta/episode_ends"][:][idx] - a)
    goal = g["meta/demo_goal"][demo] if "demo_goal" in g["meta"] else np.asarray(store.manifest(version)["goal"])
    return tuple(
        Clip(g[f"{grp}/object_pose"][a:b], g[f"{grp}/robot_q"][a:b], ends, np.asarray(goal, float), label)
        for grp, label in (("data", "executed"), ("plan", "planned"))
    )


def demo_end_poses(store: DatasetStore, version: str) -> list[list[float] | None]:
    """Each demo's executed end pose: the last object pose of its last chunk (None for a demo
    without chunks, which only versions published before those were rejected hold)."""
    g = store.open(version)
    n = int(g["meta/demo_seed"].shape[0])
    ends = np.asarray(g["meta/episode_ends"][:], np.int64)
    demo = np.asarray(g["meta/episode_demo"][:], np.int64)
    last = np.full(n, -1, np.int64)
    np.maximum.at(last, demo, np.arange(len(demo)))  # each demo's last episode
    have = np.flatnonzero(last >= 0)
    poses = np.asarray(g["data/object_pose"].oindex[ends[last[have]] - 1, :], float)
    out: list[list[float] | None] = [None] * n
    for i, p in zip(have, poses):
        out[int(i)] = [round(float(x), 6) for x in p]
    return out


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
