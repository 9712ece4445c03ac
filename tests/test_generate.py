"""Generation on a real local Ray: byte-identical data for any worker count and after a killed
worker, the published layout read with plain zarr, and the command line."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zarr

from factory.data.store import Store
from factory.tasks import get_task
from schemas.job import JobSpec
from schemas.manifest import data_identity, settings_of
from workers.job import run_job
from workers.shard import demo_seeds, shard_seed

SPEC = dict(task="iiwa_bimanual", planner="greedy", num_demos=2, seed=3, shard_size=1)


@pytest.fixture(scope="module")
def ray_home(ray_info):
    return ray_info


def data_bytes(store, version):
    """Every published file except the manifest (which records time, workers and code version)."""
    root = store.path(version)
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "manifest.json" and p.relative_to(root).as_posix() != "zarr.json"
    }


@pytest.fixture(scope="module")
def one_worker(shared_job):
    """SPEC on one worker: the session's tiny dataset (tiny_dataset) is the same job on two."""
    return shared_job(JobSpec(**SPEC, workers=1))


def test_embedded_ray_is_bound_to_loopback(ray_home):
    assert ray_home["address"] == "embedded"
    assert ray_home["nodes"] == ["127.0.0.1"]


def test_shard_seeds_are_spawned_from_the_job_seed():
    assert (
        shard_seed(7, 4).generate_state(4).tolist() == np.random.SeedSequence(7).spawn(5)[4].generate_state(4).tolist()
    )
    assert demo_seeds(7, 4, 3) != demo_seeds(7, 5, 3)
    assert len(set(demo_seeds(7, 0, 50))) == 50


def test_layout_contract_with_plain_zarr(one_worker):
    store, version = one_worker
    assert version == "v1"
    g = zarr.open_group(store.path("v1"), mode="r")
    man = store.manifest("v1")
    pose, q, act = g["data/object_pose"][:], g["data/robot_q"][:], g["data/action"][:]
    ends, demo, cend = g["meta/episode_ends"][:], g["meta/episode_demo"][:], g["meta/episode_contact_end"][:]
    assert pose.dtype == np.float32 and pose.shape[1] == 3 and q.shape == act.shape == (len(pose), 6)
    assert ends.dtype == np.int64 and ends[-1] == len(pose) == man["num_steps"]
    assert np.all(np.diff(ends) > 0) and len(ends) == man["num_episodes"]
    assert demo.tolist() == sorted(demo.tolist()) and set(demo.tolist()) == {0, 1}
    starts = np.concatenate([[0], ends[:-1]])
    assert np.all((cend >= starts) & (cend <= ends))
    assert g["plan/episode_ends"][:].tolist() == ends.tolist() and g["plan/object_pose"].shape == pose.shape
    # Yaw is unwrapped along time within each episode: no jumps of anything like 2 pi.
    for a, b in zip(starts, ends):
        assert np.max(np.abs(np.diff(pose[a:b, 2])), initial=0) < 1.0
    # Normalisation statistics describe the stored arrays.
    st = man["fields"]["data/robot_q"]
    assert st["shape"] == [len(pose), 6]
    assert np.allclose(st["mean"], q.mean(0), atol=1e-5) and np.allclose(st["max"], q.max(0))
    assert man["num_demos"] == 2 and man["num_demos_attempted"] >= 2 and man["seed"] == 3
    assert man["job"]["workers"] == 1 and man["code_version"]["git_commit"]
    assert set(man["entropy"]) >= {"velocity_linear", "velocity_angular", "progress", "regrasp", "h_a"}
    assert man["entropy"]["h_a"] == 60 and len(man["entropy"]["regrasp"]["p"]) == 25
    assert store.verify("v1") == []


def test_identical_bytes_with_one_and_two_workers(one_worker, tiny_dataset):
    (store1, v1), (store2, v2) = one_worker, tiny_dataset
    assert store2.manifest(v2)["job"] == {**store1.manifest(v1)["job"], "workers": 2}
    assert data_bytes(store2, v2) == data_bytes(store1, v1)
    m1, m2 = store1.manifest(v1), store2.manifest(v2)
    assert m1["files"] == m2["files"] and m1["entropy"] == m2["entropy"]


@pytest.fixture(scope="module")
def open_loop(shared_job):
    return shared_job(JobSpec(**SPEC, workers=1, execution="open-loop"))


def test_execution_mode_is_recorded_and_part_of_the_data_identity(one_worker, open_loop):
    (s_closed, v_closed), (s_open, v_open) = one_worker, open_loop
    m_open, m_closed = s_open.manifest(v_open), s_closed.manifest(v_closed)
    assert m_open["execution"] == m_open["config"]["rollout"]["execution"] == "open-loop"
    assert m_closed["execution"] == m_closed["config"]["rollout"]["execution"] == "closed-loop"
    assert JobSpec(**SPEC).data_identity() != JobSpec(**SPEC, execution="open-loop").data_identity()
    # Same seeds, same plans, different execution: the recorded data differ.
    assert data_bytes(s_open, v_open) != data_bytes(s_closed, v_closed)
    # Every execution parameter is in the manifest.
    mj = m_closed["config"]["mujoco"]
    assert {"timestep", "impratio", "solref", "table", "object_damping"} <= set(mj)
    assert m_open["config"]["planner"]["grasp_candidates"] >= 1


def test_open_loop_bytes_are_the_same_with_two_workers(open_loop, shared_job):
    store2, v2 = shared_job(JobSpec(**SPEC, workers=2, execution="open-loop"))
    assert data_bytes(store2, v2) == data_bytes(*open_loop)


def test_worker_killed_mid_shard_loses_and_duplicates_nothing(one_worker, tmp_path, monkeypatch):
    monkeypatch.setenv("FACTORY_FAILPOINT", "kill_shard:0")  # SIGKILL the worker during shard 0's first run
    store2 = Store(tmp_path)
    res = run_job(JobSpec(**SPEC, workers=2), store2.home)
    assert (tmp_path / "staging").exists() and not any((tmp_path / "staging").iterdir())
    assert data_bytes(store2, res.version) == data_bytes(*one_worker)


def test_a_demo_replays_from_its_recorded_seed(one_worker):
    from factory.sim.demo import make_demo
    from factory.tasks import get_task

    store, version = one_worker
    g = store.open(version)
    seed = int(g["meta/demo_seed"][1])
    ends, demo = g["meta/episode_ends"][:], g["meta/episode_demo"][:]
    a = int(ends[np.flatnonzero(demo == 1)[0] - 1])
    replay = make_demo(get_task("iiwa_bimanual"), "greedy", seed)
    pose = np.concatenate([e.object_pose for e in replay.rollout.episodes]).astype(np.float32)
    assert np.array_equal(pose, g["data/object_pose"][a : a + len(pose)])


def cli(*args, home, **kw):
    return subprocess.run(
        [sys.executable, "-m", "api.cli", *args, "--home", str(home)], capture_output=True, text=True, **kw
    )


@pytest.mark.parametrize(
    "args, field",
    [
        (["--num-demos", "0"], "--num-demos"),
        (["--num-demos", "-3"], "--num-demos"),
        (["--num-demos", "1000000000"], "--num-demos"),
        (["--num-demos", "2", "--task", "allegro"], "--task"),
        (["--num-demos", "2", "--planner", "prm"], "--planner"),
        (["--num-demos", "2", "--workers", "0"], "--workers"),
        (["--num-demos", "2", "--seed", "-1"], "--seed"),
        (["--num-demos", "x"], "--num-demos"),
        (["--num-demos", "2", "--execution", "openloop"], "--execution"),
        (["--num-demos", "2", "--job-id", "../x"], "--job-id"),
    ],
)
def test_generate_refuses_bad_input_before_any_work(tmp_path, args, field):
    r = cli("generate", *args, home=tmp_path)
    assert r.returncode == 2, r.stderr
    assert field in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not tmp_path.exists() or not any(tmp_path.iterdir())  # nothing created, Ray never started


def test_datasets_commands(one_worker, tmp_path):
    store, _ = one_worker  # read only: every command here reads
    home = store.home
    r = cli("datasets", "list", home=home)
    assert r.returncode == 0 and "v1" in r.stdout and "greedy" in r.stdout
    r = cli("datasets", "show", "v1", "--json", home=home)
    assert json.loads(r.stdout) == store.manifest("v1")
    r = cli("datasets", "show", "v1", home=home)
    assert "velocity entropy, linear" in r.stdout and "data/object_pose" in r.stdout
    r = cli("datasets", "verify", "v1", home=home)
    assert r.returncode == 0 and "OK" in r.stdout
    r = cli("datasets", "compare", "v1", "v1", home=home)
    assert r.returncode == 0 and r.stdout.count("v1") == 2
    for args in (("show", "v99"), ("verify", "v0"), ("compare", "v1", "v7")):
        r = cli("datasets", *args, home=home)
        assert r.returncode == 2 and "error" in r.stderr


def test_generate_prints_the_version_last_and_ctrl_c_publishes_nothing(tmp_path):
    r = cli("generate", "--num-demos", "1", "--seed", "5", "--workers", "1", "--quiet", home=tmp_path, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "v1"
    # Ctrl-C in the middle of a job: no new version, staging removed.
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "api.cli",
            "generate",
            "--num-demos",
            "20",
            "--workers",
            "1",
            "--quiet",
            "--home",
            str(tmp_path),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and not list((tmp_path / "staging").glob("*/shards/shard-*.npz")):
        time.sleep(0.2)  # the first shard is written: Ray is up and the job is mid-way
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert Store(tmp_path).versions() == ["v1"]
    assert not [d for d in (tmp_path / "staging").iterdir() if d.is_dir()]


def test_a_named_run_stopped_with_ctrl_c_resumes_from_its_shards(tmp_path):
    """`factory generate --job-id`: Ctrl-C keeps the finished shards, and the same command
    resumes from them and publishes."""
    cmd = [sys.executable, "-m", "api.cli", "generate", "--num-demos", "3", "--seed", "3", "--shard-size", "1"]
    cmd += ["--workers", "1", "--quiet", "--job-id", "long-run", "--home", str(tmp_path)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    shards = tmp_path / "staging" / "long-run" / "shards"
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and not list(shards.glob("shard-*.npz")):
        time.sleep(0.2)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "--job-id long-run to resume" in err
    kept = list(shards.glob("shard-*.npz"))
    assert kept and Store(tmp_path).versions() == []
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "v1"
    man = Store(tmp_path).manifest("v1")
    assert man["job_id"] == "long-run" and man["generation"]["resumed_attempts"] >= len(kept)
    assert not shards.exists()  # published: staging removed
    # Once published, the same named run returns that version and makes nothing.
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip().splitlines()[-1] == "v1", r.stderr
    assert "already published as v1" in r.stdout and Store(tmp_path).versions() == ["v1"]


def test_resume_reuses_finished_shards_even_with_gaps(one_worker, tmp_path):
    # A job stopped with only shard 1 finished: running it again under the same id computes the
    # missing shard 0, reuses shard 1 untouched, and publishes the same bytes as a clean run.
    from workers.shard import run_shard, shard_path

    store2 = Store(tmp_path)
    spec = JobSpec(**SPEC, workers=2)
    shards = tmp_path / "staging" / "job-resume" / "shards"
    shards.mkdir(parents=True)
    run_shard(spec.model_dump_json(), 1, str(shards))
    # What an earlier run of this job leaves beside its shards: the identity they were made with.
    task = get_task(spec.task)
    identity = data_identity(spec, settings_of(task, spec.planner, spec.execution), task)
    (shards.parent / "identity.json").write_text(json.dumps(identity))
    inode = shard_path(shards, 1).stat().st_ino
    seen = []

    def on_progress(p):
        seen.append((p.attempted, shard_path(shards, 1).stat().st_ino))

    res = run_job(spec, store2.home, job_id="job-resume", on_progress=on_progress)
    assert data_bytes(store2, res.version) == data_bytes(*one_worker)
    assert seen[0] == (1, inode)  # reported before any work: the reused shard's attempt
    assert all(ino == inode for _, ino in seen)  # shard 1's file was never rewritten
    assert not shards.exists()  # staging removed after publishing


def test_bucket_home_job_matches_a_local_run_byte_for_byte(one_worker, bucket_home, monkeypatch):
    # Shards go straight to the bucket's staging from the Ray workers; a worker killed in shard
    # 1 is retried; the published objects hash the same as the one-worker local run's files.
    from factory.data.store import open_store

    store1, v1 = one_worker
    monkeypatch.setenv("FACTORY_FAILPOINT", "kill_shard:1")
    res = run_job(JobSpec(**SPEC, workers=2), bucket_home)
    bucket = open_store(bucket_home)
    assert bucket.versions() == [res.version] and bucket.verify(res.version) == []
    assert bucket.manifest(res.version)["files"] == store1.manifest(v1)["files"]
    assert bucket.clean_staging() == []  # the job removed its staging, marker objects included
    g = bucket.open(res.version)
    np.testing.assert_array_equal(g["data/action"][:], store1.open(v1)["data/action"][:])


# Two one-attempt shards of each task and execution mode (planner None: the task's default).
WORKER_COUNT_JOBS = [
    ("iiwa_bimanual", "greedy", "closed-loop", 3),
    ("iiwa_bimanual", "greedy", "open-loop", 3),
    ("allegro_hand_yaw", None, "closed-loop", 3),
    ("allegro_hand_yaw", None, "open-loop", 3),
]


@pytest.mark.parametrize("task,planner,execution,seed", WORKER_COUNT_JOBS)
def test_published_bytes_are_the_same_for_one_and_two_workers(shared_job, task, planner, execution, seed):
    """Two one-attempt shards: one worker runs both in turn on the models it caches
    (workers/shard.py), two workers run one each. Ray reuses its worker processes from job to job,
    so a shard also runs after other jobs' demos on the same models; the session's jobs may even
    be made in different test processes, on different Ray instances."""
    published = {}
    for workers in (1, 2):
        spec = JobSpec(
            task=task, planner=planner, execution=execution, num_demos=2, seed=seed, shard_size=1, workers=workers
        )
        published[workers] = data_bytes(*shared_job(spec))
    assert published[1] and published[2] == published[1]
