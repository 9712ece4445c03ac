"""`factory datasets export`: a LeRobot v3.0 dataset and a Diffusion Policy replay buffer (Zarr
format 2), each checked against the version's own arrays, the latter with zarr-python 2 in an
environment of its own; the LeRobot loader check is opt-in (`make test-lerobot`)."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from factory.data.export import export


def cli(*args):
    return subprocess.run([sys.executable, "-m", "api.cli", *args], capture_output=True, text=True)


@pytest.fixture(scope="module")
def exported(tiny_dataset, tmp_path_factory):
    store, version = tiny_dataset
    root = tmp_path_factory.mktemp("export")
    out = {}
    for name, fmt, extra in (
        ("lerobot", "lerobot", []),
        ("diffusion-policy", "diffusion-policy", []),
        ("lerobot-videos", "lerobot", ["--videos"]),
    ):
        r = cli(
            "datasets", "export", version, "--home", str(store.home), "--format", fmt, "--out", str(root / name), *extra
        )
        assert r.returncode == 0, r.stderr
        out[name] = root / name
    return store, version, out


def test_lerobot_videos_hold_a_frame_per_step(exported):
    import imageio.v2 as imageio

    store, version, out = exported
    root = out["lerobot-videos"]
    info = json.loads((root / "meta" / "info.json").read_text())
    feat = info["features"]["observation.images.top"]
    assert feat["dtype"] == "video" and feat["shape"] == [192, 256, 3] and info["video_path"].startswith("videos/")
    video = root / "videos" / "observation.images.top" / "chunk-000" / "file-000.mp4"
    reader = imageio.get_reader(video)
    assert reader.count_frames() == store.manifest(version)["num_steps"]
    eps = pq.read_table(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pydict()
    fps = info["fps"]
    np.testing.assert_allclose(
        eps["videos/observation.images.top/from_timestamp"], np.array(eps["dataset_from_index"]) / fps
    )
    np.testing.assert_allclose(
        eps["videos/observation.images.top/to_timestamp"], np.array(eps["dataset_to_index"]) / fps
    )
    # The rest of the export is the state-only one.
    same = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet")
    assert same.equals(pq.read_table(out["lerobot"] / "data" / "chunk-000" / "file-000.parquet"))


def test_lerobot_export_matches_the_version(exported):
    store, version, out = exported
    root = out["lerobot"]
    g = store.open(version)
    ends = g["meta/episode_ends"][:]
    info = json.loads((root / "meta" / "info.json").read_text())
    man = store.manifest(version)
    assert info["codebase_version"] == "v3.0" and info["fps"] == round(1 / man["dt"])
    assert info["total_frames"] == man["num_steps"] and info["total_episodes"] == len(ends)
    data = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    assert len(data["index"]) == man["num_steps"]  # a row per step
    state = np.array(data["observation.state"], np.float32)
    np.testing.assert_array_equal(state[:, :3], g["data/object_pose"][:])
    np.testing.assert_array_equal(state[:, 3:], g["data/robot_q"][:])
    np.testing.assert_array_equal(np.array(data["action"], np.float32), g["data/action"][:])
    assert info["features"]["observation.state"]["shape"] == [state.shape[1]]
    assert len(info["features"]["observation.state"]["names"]) == state.shape[1]
    # Episodes are the version's chunks: the same boundaries, frame indices restarting at 0.
    eps = pq.read_table(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pydict()
    assert eps["dataset_to_index"] == ends.tolist()
    assert eps["dataset_from_index"] == [0, *ends[:-1].tolist()]
    frame, episode = np.array(data["frame_index"]), np.array(data["episode_index"])
    assert (frame[np.array(eps["dataset_from_index"])] == 0).all()
    np.testing.assert_array_equal(np.bincount(episode), np.diff([0, *ends.tolist()]))
    np.testing.assert_array_equal(
        np.array(data["demo_index"])[ends - 1], g["meta/episode_demo"][:]
    )  # each chunk keeps its demo
    np.testing.assert_allclose(np.array(data["timestamp"]), frame * man["dt"], atol=1e-5)
    tasks = pq.read_table(root / "meta" / "tasks.parquet").to_pandas()
    assert tasks["task_index"].tolist() == [0] and "iiwa_bimanual" in tasks.index[0]
    stats = json.loads((root / "meta" / "stats.json").read_text())
    np.testing.assert_allclose(stats["action"]["mean"], g["data/action"][:].mean(axis=0), rtol=1e-5)


ZARR2_READER = textwrap.dedent("""
    import sys, numpy as np, zarr
    assert zarr.__version__.startswith("2."), zarr.__version__
    g = zarr.open(sys.argv[1], mode="r")   # how Diffusion Policy's ReplayBuffer opens a path
    out = {f"{grp}/{k}": g[grp][k][:] for grp in ("data", "meta") for k in g[grp].array_keys()}
    np.savez(sys.argv[2], **{k.replace("/", "__"): v for k, v in out.items()})
""")


@pytest.fixture(scope="session")
def zarr2_python(tmp_path_factory):
    """A Python with zarr-python 2 (and none of this project), made once per session."""
    env = tmp_path_factory.mktemp("zarr2-env")
    subprocess.run([sys.executable, "-m", "venv", str(env)], check=True)
    py = env / "bin" / "python"
    r = subprocess.run(
        [str(py), "-m", "pip", "install", "--quiet", "zarr>=2.18,<3", "numpy"], capture_output=True, text=True
    )
    if r.returncode != 0:
        pytest.skip(f"zarr-python 2 cannot be installed here: {r.stderr.strip().splitlines()[-1:]}")
    return py


def test_diffusion_policy_export_opens_with_zarr_python_2(exported, zarr2_python, tmp_path):
    store, version, out = exported
    dump = tmp_path / "dump.npz"
    r = subprocess.run(
        [str(zarr2_python), "-c", ZARR2_READER, str(out["diffusion-policy"]), str(dump)], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    got = dict(np.load(dump))
    g = store.open(version)
    for name in ("object_pose", "robot_q", "action"):
        np.testing.assert_array_equal(got[f"data__{name}"], g[f"data/{name}"][:])
    np.testing.assert_array_equal(
        got["data__state"], np.concatenate([g["data/object_pose"][:], g["data/robot_q"][:]], axis=1)
    )
    np.testing.assert_array_equal(got["meta__episode_ends"], g["meta/episode_ends"][:])
    np.testing.assert_array_equal(got["meta__episode_demo"], g["meta/episode_demo"][:])
    assert got["data__goal"].shape == (len(got["data__action"]), 3)


def test_export_refuses_an_unknown_version_and_a_non_empty_folder(tiny_dataset, tmp_path):
    store, version = tiny_dataset
    r = cli("datasets", "export", "v99", "--home", str(store.home), "--format", "lerobot", "--out", str(tmp_path / "a"))
    assert r.returncode == 2 and "v99 not found" in r.stderr and not (tmp_path / "a").exists()
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "keep.txt").write_text("mine")
    r = cli(
        "datasets", "export", version, "--home", str(store.home), "--format", "lerobot", "--out", str(tmp_path / "b")
    )
    assert r.returncode == 2 and "not an empty folder" in r.stderr
    assert [p.name for p in (tmp_path / "b").iterdir()] == ["keep.txt"]  # untouched
    r = cli("datasets", "export", version, "--home", str(store.home), "--format", "hdf5", "--out", str(tmp_path / "c"))
    assert r.returncode == 2 and "invalid choice" in r.stderr
    # A failed export leaves nothing behind (here: the version's arrays become unreadable midway).
    bad = tmp_path / "d"
    with pytest.raises(KeyError):
        export(_Broken(store), version, "lerobot", bad)
    assert not bad.exists() and not list(tmp_path.glob(".d.*"))


class _Broken:
    """A store whose version opens without its data group (a damaged copy)."""

    def __init__(self, store):
        self.store = store

    def manifest(self, version):
        return self.store.manifest(version)

    def open(self, version):
        return {"meta/episode_ends": self.store.open(version)["meta/episode_ends"]}


LEROBOT_READER = textwrap.dedent("""
    import json, sys
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    # pyav: torchcodec needs FFmpeg's shared libraries, which this machine does not have.
    ds = LeRobotDataset("contact-factory/export", root=sys.argv[1], video_backend="pyav")
    item = ds[int(sys.argv[2])]
    video = item.get("observation.images.top")
    if video is not None:  # (3, H, W) floats in [0, 1] -> (H, W, 3) bytes, for the parent to compare
        np.save(sys.argv[3], (video.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8))
    print(json.dumps({"episodes": ds.num_episodes, "frames": ds.num_frames, "fps": ds.fps,
                      "state": item["observation.state"].tolist(), "action": item["action"].tolist(),
                      "episode": int(item["episode_index"]), "frame": int(item["frame_index"])}))
""")


@pytest.mark.lerobot
@pytest.mark.parametrize("export_name", ["lerobot", "lerobot-videos"])
def test_lerobot_loads_the_export_with_its_own_dataset_class(exported, export_name, tmp_path):
    """LeRobot 0.4.4 (the last on Python 3.11; it needs torch < 2.11, a download of several GB
    here) in its own environment: $LEROBOT_PYTHON, or .venv-lerobot made by `make test-lerobot`."""
    store, version, out = exported
    py = Path(
        os.environ.get("LEROBOT_PYTHON", Path(__file__).resolve().parents[1] / ".venv-lerobot" / "bin" / "python")
    )
    if not py.exists():
        pytest.skip(f"no LeRobot environment at {py}: run `make test-lerobot`")
    man = store.manifest(version)
    g = store.open(version)
    i = int(g["meta/episode_ends"][0]) + 3  # the 4th frame of the second episode
    frame_file = tmp_path / "frame.npy"
    r = subprocess.run(
        [str(py), "-c", LEROBOT_READER, str(out[export_name]), str(i), str(frame_file)], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["episodes"] == man["num_episodes"] and got["frames"] == man["num_steps"]
    assert got["fps"] == round(1 / man["dt"]) and (got["episode"], got["frame"]) == (1, 3)
    state = np.concatenate([g["data/object_pose"][i], g["data/robot_q"][i]])
    np.testing.assert_allclose(got["state"], state, rtol=0, atol=1e-7)
    np.testing.assert_allclose(got["action"], g["data/action"][i], rtol=0, atol=1e-7)
    if export_name == "lerobot-videos":
        # LeRobot's timestamp lookup lands on the MP4's frame i: the frame rendered for step i.
        import imageio.v2 as imageio

        video = out[export_name] / "videos" / "observation.images.top" / "chunk-000" / "file-000.mp4"
        reader = imageio.get_reader(video)
        theirs = np.load(frame_file).astype(int)
        diff = {k: float(np.abs(theirs - reader.get_data(k).astype(int)).mean()) for k in (i - 1, i, i + 1)}
        assert theirs.shape == (192, 256, 3) and min(diff, key=diff.get) == i and diff[i] < 2.0, diff
