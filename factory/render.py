"""Pictures of a demo: an offscreen MuJoCo video (or frames) and a top-view plot of the object path."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from factory.rollout import Rollout
from factory.tasks import Task


class Recorded:
    """Recorded states shaped like a Rollout for the renderer: one episode of poses and joints."""

    episodes: tuple

    def __init__(self, object_pose, robot_q):
        ep = type("Episode", (), {})()
        ep.object_pose, ep.robot_q = object_pose, robot_q
        self.episodes = (ep,)


def _frames(task: Task, ro: Rollout | Recorded, width: int, height: int, stride: int = 1):
    """Render every `stride`-th recorded sample from the recorded state (the planar pose and joints)."""
    import mujoco

    from factory.mujoco_model import build_mujoco_world

    world = build_mujoco_world(task.scene)
    cam = mujoco.MjvCamera()
    view = task.camera
    cam.lookat[:] = view.lookat
    cam.distance, cam.elevation, cam.azimuth = view.distance, view.elevation, view.azimuth
    with mujoco.Renderer(world.model, height, width) as r:
        for e in ro.episodes:
            for pose, joints in zip(e.object_pose[::stride], e.robot_q[::stride]):
                world.set_plan_state(np.concatenate([pose, joints]))
                r.update_scene(world.data, camera=cam)
                yield r.render()


def write_video(
    task: Task, ro: Rollout | Recorded, path: str | Path, width: int = 640, height: int = 480, stride: int = 1
) -> int:
    """An MP4 of the executed demo at its recording rate (`stride` times real time); returns the frame count."""
    import imageio.v2 as imageio

    fps = int(round(1.0 / task.data_dt))
    n = 0
    with imageio.get_writer(str(path), fps=fps, codec="libx264", macro_block_size=1) as w:
        for frame in _frames(task, ro, width, height, stride):
            w.append_data(frame)  # type: ignore[attr-defined]  # imageio's get_writer returns a Writer
            n += 1
    return n


def write_frames(task: Task, ro: Rollout | Recorded, folder: str | Path, width: int = 640, height: int = 480) -> int:
    """One PNG per recorded sample in `folder`; returns the number of frames."""
    import imageio.v2 as imageio

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    n = 0
    for n, frame in enumerate(_frames(task, ro, width, height), start=1):
        imageio.imwrite(folder / f"frame_{n - 1:05d}.png", frame)
    return n


def plot_top_view(task: Task, ro: Rollout, path: str | Path, title: str = "") -> None:
    """Top view of the object's path, planned (dashed) against executed, regrasps marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6.5))
    lb, ub = task.pose_lb, task.pose_ub
    ax.add_patch(
        plt.Rectangle(
            (float(lb[0]), float(lb[1])), *(ub[:2] - lb[:2]), fill=False, ls=":", color="gray", label="pose bounds"
        )
    )
    for i, e in enumerate(ro.episodes):
        c = plt.cm.viridis(i / max(1, len(ro.episodes) - 1))
        ax.plot(e.plan_object_pose[:, 0], e.plan_object_pose[:, 1], "--", color=c, lw=1)
        ax.plot(e.object_pose[:, 0], e.object_pose[:, 1], "-", color=c, lw=2)
        k = min(e.contact_end, len(e) - 1)
        ax.plot(*e.object_pose[k, :2], "x", color="red", ms=8, label="regrasp" if i == 0 else None)
        p = e.object_pose[-1]
        ax.arrow(p[0], p[1], 0.05 * np.cos(p[2]), 0.05 * np.sin(p[2]), color=c, head_width=0.012)
    g = task.goal
    ax.add_patch(
        plt.Circle((float(g[0]), float(g[1])), task.success_position, color="green", alpha=0.2, label="goal region")
    )
    ax.plot([], [], "k--", lw=1, label="planned")
    ax.plot([], [], "k-", lw=2, label="executed")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or f"{task.name}: object path")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
