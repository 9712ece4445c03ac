"""Export a published version to formats other tools read: Diffusion Policy's replay buffer
(Zarr format 2) and LeRobot's dataset format v3.0 (parquet).

Both exports keep the version's episodes: one episode per chunk. A chunk starts from the plan's
state, not from where the previous chunk's execution ended (the reset of the paper's chunked
execution), so a demo is not one continuous recording, and a tool that treats an episode as one
(frame differences, video, an observation history) must not see across a reset.
`demo_index` (LeRobot) and `meta/episode_demo` (Diffusion Policy) say which demo a chunk
belongs to.

An export is written into a temporary sibling of `out` and renamed into place when complete,
so a failed export leaves nothing behind, and `out` must not exist or be empty.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from factory.data.format import DatasetStore, StoreError

FORMATS = ("diffusion-policy", "lerobot")
LEROBOT_VERSION = "v3.0"
LEROBOT_CHUNKS_SIZE = 1000


class ExportError(StoreError):
    """The export cannot be written (an output folder in the way, an unknown format)."""


@dataclass(frozen=True)
class VersionArrays:
    """What both exports read of a version: the arrays, and the names of their columns."""

    object_pose: np.ndarray  # (T, 3 or 7)
    robot_q: np.ndarray  # (T, n)
    action: np.ndarray  # (T, n)
    episode_ends: np.ndarray  # (E,)
    episode_demo: np.ndarray  # (E,)
    demo_goal: np.ndarray  # (N, 3 or 7)
    dt: float
    task: str
    planner: str
    version: str
    pose_names: list[str]
    joint_names: list[str]

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    @property
    def state(self) -> np.ndarray:
        return np.concatenate([self.object_pose, self.robot_q], axis=1).astype(np.float32)

    def step_goal(self) -> np.ndarray:
        """The demo's goal pose at every step (T, 3 or 7)."""
        per_episode = self.demo_goal[self.episode_demo].astype(np.float32)
        return np.repeat(per_episode, np.diff(np.concatenate([[0], self.episode_ends])), axis=0)


def read_version(store: DatasetStore, version: str) -> VersionArrays:
    from factory.tasks import get_task

    man = store.manifest(version)
    g = store.open(version)
    task = get_task(man["task"])
    pose = g["data/object_pose"][:]
    names = ["x", "y", "yaw"] if pose.shape[1] == 3 else ["x", "y", "z", "qx", "qy", "qz", "qw"]
    meta = g["meta"]
    goal = meta["demo_goal"][:] if "demo_goal" in meta else np.tile(np.asarray(man["goal"]), (man["num_demos"], 1))
    return VersionArrays(
        object_pose=pose,
        robot_q=g["data/robot_q"][:],
        action=g["data/action"][:],
        episode_ends=g["meta/episode_ends"][:].astype(np.int64),
        episode_demo=g["meta/episode_demo"][:].astype(np.int64),
        demo_goal=np.asarray(goal),
        dt=float(man["dt"]),
        task=man["task"],
        planner=man["planner"],
        version=version,
        pose_names=[f"object.{n}" for n in names],
        joint_names=task.scene.joint_names(),
    )


def _atomic_folder(out: Path, write: Callable[[Path], None]) -> Path:
    """Run `write(tmp)` into a temporary sibling of `out`, then rename it to `out`."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ExportError(f"--out {out} exists and is not an empty folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        write(tmp)
        if out.exists():
            out.rmdir()
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


# --- Diffusion Policy ----------------------------------------------------------------------------


def export_diffusion_policy(store: DatasetStore, version: str, out: Path) -> Path:
    """`data/{object_pose, robot_q, state, action, goal}` and `meta/{episode_ends, episode_demo}`
    in Zarr format 2, Blosc-compressed: what Diffusion Policy's ReplayBuffer opens with
    zarr-python 2 (`ReplayBuffer.copy_from_path(out, keys=["state", "action"])`)."""
    import numcodecs
    import zarr

    v = read_version(store, version)

    def write(root: Path) -> None:
        g = zarr.open_group(root, mode="w", zarr_format=2)
        g.attrs.update({"source": f"contact-factory {v.task} {v.version} ({v.planner})", "dt": v.dt})
        compressor = numcodecs.Blosc(cname="zstd", clevel=5, shuffle=numcodecs.Blosc.SHUFFLE)
        data = g.require_group("data")
        columns = {
            "object_pose": v.object_pose,
            "robot_q": v.robot_q,
            "state": v.state,
            "action": v.action,
            "goal": v.step_goal(),
        }
        for name, arr in columns.items():
            arr = np.ascontiguousarray(arr, np.float32)
            data.create_array(name, data=arr, chunks=(min(len(arr), 10_000), arr.shape[1]), compressors=compressor)
        meta = g.require_group("meta")
        for name, arr in (("episode_ends", v.episode_ends), ("episode_demo", v.episode_demo)):
            meta.create_array(name, data=arr, chunks=(max(len(arr), 1),), compressors=compressor)
        names = {"state": v.pose_names + v.joint_names, "action": v.joint_names, "goal": v.pose_names}
        data.attrs.update({"names": names})

    return _atomic_folder(out, write)


# --- LeRobot -------------------------------------------------------------------------------------


def _task_text(v: VersionArrays) -> str:
    return f"{v.task}: move the object to the goal pose ({v.planner} planner data)"


def _feature(dtype: str, names: list[str] | None, n: int = 1) -> dict:
    return {"dtype": dtype, "shape": [n], "names": names}


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    return {
        "min": x.min(axis=0).tolist(),
        "max": x.max(axis=0).tolist(),
        "mean": x.mean(axis=0).tolist(),
        "std": x.std(axis=0).tolist(),
        "count": [len(x)],
    }


def lerobot_frames(v: VersionArrays) -> dict[str, np.ndarray]:
    """Every column of the data file, one row per step."""
    T = len(v.action)
    starts = v.episode_starts
    episode = np.repeat(np.arange(len(v.episode_ends)), np.diff(np.concatenate([[0], v.episode_ends])))
    frame = np.arange(T) - starts[episode]
    return {
        "observation.state": v.state,
        "observation.goal": v.step_goal(),
        "action": v.action.astype(np.float32),
        "timestamp": (frame * v.dt).astype(np.float32),
        "frame_index": frame.astype(np.int64),
        "episode_index": episode.astype(np.int64),
        "index": np.arange(T, dtype=np.int64),
        "task_index": np.zeros(T, np.int64),
        "demo_index": v.episode_demo[episode].astype(np.int64),
    }


VIDEO_KEY = "observation.images.top"


def _write_video(store: DatasetStore, version: str, v: VersionArrays, path: Path, size: tuple[int, int]) -> None:
    """Every step rendered (the renderer of `factory datasets render`), all episodes in one MP4
    at the dataset's rate: frame k is step k, at k / fps, as LeRobot's v3.0 layout expects."""
    import imageio.v2 as imageio

    from factory.sim.render import Clip, _frames
    from factory.tasks import get_task

    task = get_task(v.task)
    starts, ends = v.episode_starts, v.episode_ends
    path.parent.mkdir(parents=True, exist_ok=True)
    fps = round(1.0 / v.dt)
    with imageio.get_writer(str(path), fps=fps, codec="libx264", macro_block_size=1, pixelformat="yuv420p") as w:
        for demo in np.unique(v.episode_demo):
            eps = np.flatnonzero(v.episode_demo == demo)
            a, b = int(starts[eps[0]]), int(ends[eps[-1]])
            clip = Clip(v.object_pose[a:b], v.robot_q[a:b], tuple(int(e) - a for e in ends[eps]), v.demo_goal[demo])
            for frame in _frames(task, [clip], *size):
                w.append_data(frame)  # type: ignore[attr-defined]  # imageio's get_writer returns a Writer


def export_lerobot(
    store: DatasetStore, version: str, out: Path, videos: bool = False, size: tuple[int, int] = (256, 192)
) -> Path:
    """A LeRobot dataset, format v3.0: meta/info.json, meta/stats.json, meta/tasks.parquet,
    meta/episodes/chunk-000/file-000.parquet, data/chunk-000/file-000.parquet; with `videos`,
    also videos/observation.images.top/chunk-000/file-000.mp4 (every step rendered, `size`
    = (width, height): about 15 ms a frame on one core here, 17 minutes for 70,000 steps)."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    v = read_version(store, version)
    cols = lerobot_frames(v)
    E, T = len(v.episode_ends), len(v.action)
    state_names = v.pose_names + [f"joint.{n}" for n in v.joint_names]
    features = {
        "observation.state": _feature("float32", state_names, len(state_names)),
        "observation.goal": _feature("float32", v.pose_names, len(v.pose_names)),
        "action": _feature("float32", [f"joint.{n}" for n in v.joint_names], len(v.joint_names)),
        "timestamp": _feature("float32", None),
        "frame_index": _feature("int64", None),
        "episode_index": _feature("int64", None),
        "index": _feature("int64", None),
        "task_index": _feature("int64", None),
        "demo_index": _feature("int64", None),
    }
    fps = round(1.0 / v.dt)
    if videos:
        features[VIDEO_KEY] = {
            "dtype": "video",
            "shape": [size[1], size[0], 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": size[1],
                "video.width": size[0],
                "video.codec": "h264",
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
            },
        }

    def column(name: str, arr: np.ndarray) -> pa.Array:
        if arr.ndim == 1:
            return pa.array(arr)
        flat = pa.array(np.ascontiguousarray(arr).reshape(-1))
        return pa.FixedSizeListArray.from_arrays(flat, arr.shape[1])

    def write(root: Path) -> None:
        (root / "data" / "chunk-000").mkdir(parents=True)
        (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
        data = pa.table({k: column(k, a) for k, a in cols.items()})
        pq.write_table(data, root / "data" / "chunk-000" / "file-000.parquet")
        # LeRobot reads the tasks as a pandas frame indexed by the task's text.
        pd.DataFrame({"task_index": [0]}, index=pd.Index([_task_text(v)], name="task")).to_parquet(
            root / "meta" / "tasks.parquet"
        )
        starts, ends = v.episode_starts, v.episode_ends
        episodes: dict[str, list] = {
            "episode_index": list(range(E)),
            "tasks": [[_task_text(v)] for _ in range(E)],
            "length": (ends - starts).tolist(),
            "data/chunk_index": [0] * E,
            "data/file_index": [0] * E,
            "dataset_from_index": starts.tolist(),
            "dataset_to_index": ends.tolist(),
            "meta/episodes/chunk_index": [0] * E,
            "meta/episodes/file_index": [0] * E,
        }
        if videos:
            _write_video(store, version, v, root / "videos" / VIDEO_KEY / "chunk-000" / "file-000.mp4", size)
            episodes[f"videos/{VIDEO_KEY}/chunk_index"] = [0] * E
            episodes[f"videos/{VIDEO_KEY}/file_index"] = [0] * E
            episodes[f"videos/{VIDEO_KEY}/from_timestamp"] = (starts / fps).tolist()
            episodes[f"videos/{VIDEO_KEY}/to_timestamp"] = (ends / fps).tolist()
        for key, arr in cols.items():
            per = [_stats(arr[a:b]) for a, b in zip(starts, ends)]
            for stat in ("min", "max", "mean", "std", "count"):
                episodes[f"stats/{key}/{stat}"] = [p[stat] for p in per]
        pq.write_table(pa.table(episodes), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
        stats = {k: _stats(a) for k, a in cols.items()}
        (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=1) + "\n")
        size_mb = (root / "data" / "chunk-000" / "file-000.parquet").stat().st_size / 1e6
        info = {
            "codebase_version": LEROBOT_VERSION,
            "robot_type": v.task,
            "total_episodes": E,
            "total_frames": T,
            "total_tasks": 1,
            "chunks_size": LEROBOT_CHUNKS_SIZE,
            "data_files_size_in_mb": max(100, int(np.ceil(size_mb))),
            "video_files_size_in_mb": 500,
            "fps": fps,
            "splits": {"train": f"0:{E}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4" if videos else None,
            "features": features,
            "source": f"contact-factory {v.task} {v.version} ({v.planner}); one episode per chunk",
        }
        (root / "meta" / "info.json").write_text(json.dumps(info, indent=1) + "\n")

    return _atomic_folder(out, write)


EXPORTERS: dict[str, Callable[[DatasetStore, str, Path], Path]] = {
    "diffusion-policy": export_diffusion_policy,
    "lerobot": export_lerobot,
}


def export(store: DatasetStore, version: str, fmt: str, out: Path, videos: bool = False) -> Path:
    if fmt not in EXPORTERS:
        raise ExportError(f"unknown export format {fmt!r}; known: {', '.join(EXPORTERS)}")
    if videos and fmt != "lerobot":
        raise ExportError("--videos: only the LeRobot format holds videos")
    store.manifest(version)  # an unknown version is refused before anything is written
    if fmt == "lerobot":
        return export_lerobot(store, version, Path(out), videos=videos)
    return EXPORTERS[fmt](store, version, Path(out))
