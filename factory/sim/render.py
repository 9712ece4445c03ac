"""Pictures of a demo: an offscreen MuJoCo video (or frames, or a strip of frames in one PNG) and a
top-view plot of the object path."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from factory.tasks import Task

if TYPE_CHECKING:  # only named in annotations: rendering needs no planner (docs/architecture.md)
    from factory.sim.rollout import Rollout


class Recorded:
    """Recorded states shaped like a Rollout for the renderer: one episode of poses and joints."""

    episodes: tuple

    def __init__(self, object_pose, robot_q):
        ep = type("Episode", (), {})()
        ep.object_pose, ep.robot_q = object_pose, robot_q
        self.episodes = (ep,)


@dataclass(frozen=True)
class Clip:
    """What a video shows of one demo: poses and joints at the recording rate, where its chunks
    end (relative to its first sample), and its goal."""

    object_pose: np.ndarray
    robot_q: np.ndarray
    episode_ends: tuple[int, ...] = ()
    goal: np.ndarray | None = None
    label: str = "executed"

    @classmethod
    def of(cls, ro: Rollout | Recorded, goal=None, label: str = "executed") -> Clip:
        eps = ro.episodes
        ends = tuple(int(x) for x in np.cumsum([len(e.object_pose) for e in eps]))
        pose = np.concatenate([e.object_pose for e in eps])
        q = np.concatenate([e.robot_q for e in eps])
        return cls(pose, q, ends, None if goal is None else np.asarray(goal, float), label)


def view_camera(task: Task, world):
    """The free camera of a task's renders: its Camera's elevation and azimuth, looking at the
    workspace (workspace_camera) or, with `framing` "fixed", at the Camera's own `lookat` from
    its `distance`."""
    import mujoco

    cam = mujoco.MjvCamera()
    c = task.camera
    if c.framing == "fixed":
        cam.lookat[:], cam.distance = c.lookat, c.distance
    else:
        cam.lookat[:], cam.distance = workspace_camera(task, world)
    cam.elevation, cam.azimuth = c.elevation, c.azimuth
    return cam


def workspace_camera(task: Task, world) -> tuple[np.ndarray, float]:
    """Where to look from so the whole workspace is in view: the centre of the object's pose
    bounds and the robots' bases, and a distance that takes them all in."""
    import mujoco

    lb, ub = np.asarray(task.pose_lb, float), np.asarray(task.pose_ub, float)
    z = float(task.scene.obj.plane_height) if task.pose_size == 3 else float((lb[2] + ub[2]) / 2)
    pts = [np.array([x, y, z]) for x in (lb[0], ub[0]) for y in (lb[1], ub[1])]
    for robot in task.scene.robots:
        b = mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_BODY, f"{robot.name}/{robot.links[0].name}")
        pts.append(world.data.xpos[b].copy())
    pts_a = np.array(pts)
    centre = (pts_a.min(axis=0) + pts_a.max(axis=0)) / 2
    extent = float(np.linalg.norm(pts_a.max(axis=0) - pts_a.min(axis=0)))
    return centre, 1.9 * extent + 0.3


def _overlay(frame: np.ndarray, lines: list[str]) -> np.ndarray:
    """Text in a dark band at the top left of a frame (Pillow's built-in font)."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(frame)
    draw = ImageDraw.Draw(img)
    h = 14 * len(lines) + 8
    draw.rectangle([0, 0, max(draw.textlength(t) for t in lines) + 12, h], fill=(0, 0, 0))
    for i, t in enumerate(lines):
        draw.text((6, 4 + 14 * i), t, fill=(255, 255, 255))
    return np.asarray(img)


def _frames(task: Task, clips: list[Clip], width: int, height: int, stride: int = 1, samples=None):
    """Frames of the clips side by side (each `width` x `height`), every `stride`-th sample (or
    the sample indices `samples`), with the arms' links, the object's orientation marker, the
    goal ghost and an overlay of time, chunk and distance to the goal."""
    import mujoco

    from factory.sim.mujoco_model import build_mujoco_world

    world = build_mujoco_world(task.scene, render=True)
    mujoco.mj_forward(world.model, world.data)
    cam = view_camera(task, world)
    n = max(len(c.object_pose) for c in clips)
    goal_task = {id(c): replace(task, goal=np.asarray(c.goal, float)) if c.goal is not None else task for c in clips}
    with mujoco.Renderer(world.model, height, width) as r:
        for k in range(0, n, stride) if samples is None else samples:
            panels = []
            for c in clips:
                i = min(k, len(c.object_pose) - 1)
                world.set_goal(c.goal if c.goal is not None else task.goal)
                world.set_plan_state(np.concatenate([c.object_pose[i], c.robot_q[i]]))
                r.update_scene(world.data, camera=cam)
                chunk = int(np.searchsorted(c.episode_ends, i, side="right")) + 1 if c.episode_ends else 1
                pos_err, ang_err = goal_task[id(c)].pose_errors(c.object_pose[i])
                lines = [
                    f"{c.label}  t = {i * task.data_dt:5.1f} s",
                    f"chunk {chunk}/{max(len(c.episode_ends), 1)}",
                    f"to goal: {100 * pos_err:4.1f} cm, {np.degrees(ang_err):5.1f} deg",
                ]
                panels.append(_overlay(r.render(), lines))
            yield np.concatenate(panels, axis=1)


def write_video(
    task: Task,
    ro: Rollout | Recorded | Clip | list[Clip],
    path: str | Path,
    width: int = 640,
    height: int = 480,
    stride: int = 1,
) -> int:
    """An MP4 at the recording rate (`stride` times real time): one clip, or several side by
    side (a demo executed and planned); returns the frame count."""
    import imageio.v2 as imageio

    clips = ro if isinstance(ro, list) else [ro if isinstance(ro, Clip) else Clip.of(ro)]
    fps = int(round(1.0 / task.data_dt))
    n = 0
    with imageio.get_writer(str(path), fps=fps, codec="libx264", macro_block_size=1) as w:
        for frame in _frames(task, clips, width, height, stride):
            w.append_data(frame)  # type: ignore[attr-defined]  # imageio's get_writer returns a Writer
            n += 1
    return n


def write_frames(task: Task, ro: Rollout | Recorded, folder: str | Path, width: int = 640, height: int = 480) -> int:
    """One PNG per recorded sample in `folder`; returns the number of frames."""
    import imageio.v2 as imageio

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    n = 0
    for n, frame in enumerate(_frames(task, [Clip.of(ro)], width, height), start=1):
        imageio.imwrite(folder / f"frame_{n - 1:05d}.png", frame)
    return n


STRIP_GAP = 4  # px of white between the frames of a strip


def strip_samples(n_samples: int, n: int) -> list[int]:
    """`n` sample indices spread evenly over a clip of `n_samples`, its first and last among
    them (fewer where the clip is shorter)."""
    if n < 1:
        raise ValueError(f"a strip needs at least 1 frame, got {n}")
    return sorted({int(i) for i in np.linspace(0, n_samples - 1, n).round()})


def strip_image(task: Task, ro: Rollout | Recorded | Clip, n: int = 8, width: int = 320, height: int = 240):
    """`n` frames of a demo evenly spread over it (strip_samples), side by side with
    STRIP_GAP white pixels between them: one (height, k * width + (k - 1) * gap, 3) image."""
    clip = ro if isinstance(ro, Clip) else Clip.of(ro)
    frames = list(_frames(task, [clip], width, height, samples=strip_samples(len(clip.object_pose), n)))
    gap = np.full((height, STRIP_GAP, 3), 255, np.uint8)
    parts = [p for f in frames for p in (gap, f)][1:]
    return np.concatenate(parts, axis=1)


def write_strip(
    task: Task, ro: Rollout | Recorded | Clip, path: str | Path, n: int = 8, width: int = 320, height: int = 240
) -> int:
    """A PNG of `n` frames of a demo side by side (strip_image), for docs; returns the number
    of frames in it."""
    import imageio.v2 as imageio

    img = strip_image(task, ro, n, width, height)
    imageio.imwrite(str(path), img)
    return (img.shape[1] + STRIP_GAP) // (width + STRIP_GAP)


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
