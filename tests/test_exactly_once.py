"""Exactly-once jobs under faults: a job service process is SIGKILLed at each stage of a job (with
and without a cancel it had accepted), restarted, and must end with exactly the version or none
the user asked for; a live cancel at each stage ends CANCELLED before the commit point and is
refused with the version after it. On a local and on a bucket home.

Each job here publishes one demo (num_demos=1, shard_size=1); its shard is planned once per home
and copied into each scenario's staging, so that a scenario costs a process start, not planning.
Only the `job:planning` scenarios plan under Ray.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
import uuid
from pathlib import Path

import pytest

import factory.data.bucket
import factory.data.format
import factory.data.store
import workers.errors
import workers.job
from api.db import JobDB
from api.jobs import CancelRefused, JobManager
from factory.data.store import open_store
from factory.tasks import get_task
from schemas.job import JobSpec, JobState
from schemas.manifest import data_identity, load_manifest, settings_of
from workers.shard import run_shard, shard_name

SPEC = JobSpec(task="iiwa_bimanual", planner="greedy", num_demos=1, seed=11, shard_size=1, workers=1)

# The stages a job passes, in order; the commit point lies between publish:after_manifest and the
# store's last failpoint (the rename of a local home, the ref of a bucket home).
BEFORE_COMMIT = [
    "job:planning",
    "job:assemble",
    "job:views",
    "job:manifest",
    "publish:before_manifest",
    "publish:after_manifest",
]
AFTER_COMMIT = {
    "local": ["publish:after_rename", "job:after_publish"],
    "bucket": ["publish:after_ref", "job:after_publish"],
}
# Inside the store's publish the job holds its commit: a cancel arriving there waits for the
# commit and is refused with the version, as it is after the commit.
IN_COMMIT = {"publish:before_manifest", "publish:after_manifest"}

DRIVER = textwrap.dedent("""
    # A job service's job half (JobManager on a JobDB) in one process: `first` submits the job
    # (a QUEUED row) and runs it, SIGKILLing itself at `point` after a cancel when told to;
    # `restart` is the next start of the service. Prints the job's row as JSON.
    import json, os, signal, sys, threading, time
    from pathlib import Path
    import api.jobs, factory.data.bucket, factory.data.store, workers.job
    from api.db import JobDB
    from api.jobs import CancelRefused, JobManager
    from factory.data.store import open_store
    from schemas.job import JobSpec

    mode, home, db_path, job_id, spec_json, point, action = sys.argv[1:8]
    store = open_store(home)
    db = JobDB(Path(db_path))
    mgr = JobManager(store, db, max_running=1)

    def cancel():
        try:
            mgr.cancel(job_id)
        except CancelRefused:
            pass

    def hook(name):
        if mode != "first" or name != point:
            return
        if "cancel" in action:
            # From another thread, as the HTTP handler would: inside the commit it waits for it.
            t = threading.Thread(target=cancel, daemon=True)
            t.start()
            t.join(1.0)
        if "kill" in action:
            os.kill(os.getpid(), signal.SIGKILL)

    for module in (api.jobs, workers.job, factory.data.store, factory.data.bucket):
        module.failpoint = hook
    if point == "job:planning":
        from cluster.ray_runtime import ensure_ray
        ensure_ray(store.local, num_cpus=1)  # in the main thread, as the service does
    if mode == "first":
        spec = JobSpec.model_validate_json(spec_json)
        db.insert_job(job_id, spec.model_dump(), spec.sha256(), None)
    mgr.recover()
    deadline = time.monotonic() + 600
    while mgr._threads and time.monotonic() < deadline:
        time.sleep(0.05)
    row = db.existing(job_id)
    print(json.dumps({k: row[k] for k in ("state", "version", "attempted", "accepted", "rejected", "error")}))
""")


def expected(home_kind: str, point: str, action: str) -> str:
    """What the user asked for: 'published' (exactly one version) or 'cancelled' (none)."""
    if action == "kill":
        return "published"
    committed = point in AFTER_COMMIT[home_kind]
    if action == "cancel":  # a live cancel: refused inside and after the commit
        return "published" if committed or point in IN_COMMIT else "cancelled"
    return "published" if committed else "cancelled"  # accepted cancel, then killed


def scenarios():
    out = []
    for home_kind in ("local", "bucket"):
        for point in BEFORE_COMMIT + AFTER_COMMIT[home_kind]:
            for action in ("kill", "cancel+kill", "cancel"):
                out.append(pytest.param(home_kind, point, action, id=f"{home_kind}-{point}-{action}"))
    return out


@pytest.fixture(scope="module")
def planned_shard(tmp_path_factory) -> bytes:
    """Shard 0 of SPEC, planned and executed once (an accepted demo)."""
    folder = tmp_path_factory.mktemp("template")
    res = run_shard(SPEC.model_dump_json(), 0, str(folder))
    assert res["summaries"][0]["accepted"], res["summaries"][0]["reject_reason"]
    return (folder / shard_name(0)).read_bytes()


def _home(kind: str, tmp_path: Path, request) -> str:
    if kind == "local":
        return str(tmp_path / "home")
    request.getfixturevalue("s3_server")
    return f"s3://factory-test/exactly-once-{uuid.uuid4().hex[:10]}"


def _stage_shard(home: str, job_id: str, shard: bytes) -> None:
    """The job's staging as a run that finished its shard and then died would leave it."""
    task = get_task(SPEC.task)
    store = open_store(home)
    st = store.create_staging(job_id)
    st.write_identity(data_identity(SPEC, settings_of(task, SPEC.planner, SPEC.execution), task))
    st.shards_dir.put(shard_name(0), shard)
    st.release(remove=False)


# Each start of the service is a process forked from one that has only imported the driver's
# modules (multiprocessing's forkserver): a new process in all that the scenarios test (it has run
# nothing and holds no database, lease, thread or Ray), without an interpreter start and a second
# of imports each time. (The forkserver does not see the tests folder on its path: the modules
# are named by package; the child imports this module, whose own imports are then loaded.)
_FORKS = multiprocessing.get_context("forkserver")
_FORKS.set_forkserver_preload(
    ["pytest", "api.jobs", "workers.job", "workers.shard", "schemas.manifest", "cluster.ray_runtime", "ray"]
)


def _service_process(argv: list[str], env: dict, out: str, err: str) -> None:
    """DRIVER as `python -c DRIVER *argv` would run it: in a session of its own, with `env` as its
    whole environment and its stdout and stderr in the files `out` and `err`."""
    os.setsid()
    os.environ.clear()
    os.environ.update(env)
    for fd, path in ((1, out), (2, err)):
        os.dup2(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC), fd)
    sys.argv = ["-c", *argv]
    exec(compile(DRIVER, "<driver>", "exec"), {"__name__": "__main__"})
    sys.stdout.flush()


def _run(mode, home, db, job_id, point, action, env) -> subprocess.CompletedProcess:
    argv = [mode, home, str(db), job_id, SPEC.model_dump_json(), point, action]
    out, err = Path(db).with_name(f"{mode}.out"), Path(db).with_name(f"{mode}.err")
    p = _FORKS.Process(target=_service_process, args=(argv, env, str(out), str(err)))
    p.start()
    p.join(600)
    if p.exitcode is None:
        p.kill()
        p.join()
        raise AssertionError(f"the {mode} service process ran past 600 s: {err.read_text()[-3000:]}")
    return subprocess.CompletedProcess(argv, p.exitcode, out.read_text(), err.read_text())


def _staging_left(store, home: str, job_id: str) -> bool:
    if home.startswith("s3://"):
        return job_id in factory.data.bucket.staging_jobs(store.bucket)
    return (Path(home) / "staging" / job_id).exists()


def _check_outcome(home: str, job_id: str, row: dict, want: str) -> None:
    store = open_store(home)
    versions = store.versions()
    if want == "published":
        assert row["state"] == JobState.SUCCEEDED, f"{row['state']}: {row['error']}"
        assert versions == [row["version"]], (versions, row)
        assert store.verify(row["version"]) == []  # hashes, and counts against the arrays
        man = load_manifest(store, row["version"])
        assert man.job_id == job_id and man.num_demos == 1 and man.num_steps > 0
        assert (row["attempted"], row["accepted"]) == (man.num_demos_attempted, man.num_demos)
    else:
        assert row["state"] == JobState.CANCELLED, row
        assert versions == [], versions
    assert not _staging_left(store, home, job_id)


@pytest.mark.parametrize("home_kind,point,action", scenarios())
def test_every_fault_ends_in_one_version_or_none(home_kind, point, action, planned_shard, tmp_path, request):
    home = _home(home_kind, tmp_path, request)
    job_id = f"job-{uuid.uuid4().hex[:12]}"
    if point != "job:planning":
        _stage_shard(home, job_id, planned_shard)
    env = {**os.environ, "FACTORY_LEASE_SECONDS": "2", "FACTORY_STATE_DIR": str(tmp_path / "state")}
    db = tmp_path / "jobs.sqlite3"
    first = _run("first", home, db, job_id, point, action, env)
    if "kill" in action:
        assert first.returncode == -signal.SIGKILL, first.stderr[-3000:]
        # The restart: a bucket home's dead owner holds its lease for up to 2 s more.
        second = _run("restart", home, db, job_id, point, action, env)
        assert second.returncode == 0, second.stderr[-3000:]
        row = json.loads(second.stdout.strip().splitlines()[-1])
    else:
        assert first.returncode == 0, first.stderr[-3000:]
        row = json.loads(first.stdout.strip().splitlines()[-1])
    _check_outcome(home, job_id, row, expected(home_kind, point, action))


# --- the single scenarios, in one process -----------------------------------------------------
def _wait_done(mgr: JobManager, timeout: float = 300) -> None:
    deadline = time.monotonic() + timeout
    while mgr._threads and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not mgr._threads


class Hold:
    """A failpoint that holds the job's thread at `point` until `gate` is set."""

    def __init__(self, point: str):
        self.point, self.entered, self.gate = point, threading.Event(), threading.Event()
        self.holder: list[str] = []  # the held threads' names (a job's thread is named by its id)

    def __call__(self, name: str) -> None:
        if name == self.point:
            self.holder.append(threading.current_thread().name)
            self.entered.set()
            self.gate.wait(60)


def test_a_cancelled_resumed_job_waiting_for_a_slot_ends_cancelled(planned_shard, tmp_path, monkeypatch):
    """Two RUNNING rows after a restart and one slot: the second waits; cancelling it ends it
    CANCELLED at once and the next start publishes only the first."""
    home = str(tmp_path / "home")
    ids = [f"job-{uuid.uuid4().hex[:12]}" for _ in range(2)]
    db = JobDB(tmp_path / "jobs.sqlite3")
    for j in ids:
        _stage_shard(home, j, planned_shard)
        db.insert_job(j, SPEC.model_dump(), SPEC.sha256(), None)
        db.update(j, state=JobState.RUNNING)
    hold = Hold("job:assemble")
    monkeypatch.setattr(workers.job, "failpoint", hold)
    store = open_store(home)
    mgr = JobManager(store, db, max_running=1)
    mgr.recover()
    assert hold.entered.wait(60)  # one holds the slot (held at its assembly), the other waits
    if hold.holder[0] != ids[0]:
        ids.reverse()
    assert db.existing(ids[1])["state"] == JobState.RUNNING
    assert mgr.cancel(ids[1])["id"] == ids[1]
    staging = Path(home) / "staging" / ids[1]
    deadline = time.monotonic() + 10
    # The waiting thread marks the row CANCELLED, then removes the staging (JobManager._cancelled):
    # both within the deadline.
    while (db.existing(ids[1])["state"] != JobState.CANCELLED or staging.exists()) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert db.existing(ids[1])["state"] == JobState.CANCELLED
    assert not staging.exists()
    hold.gate.set()
    _wait_done(mgr)
    assert db.existing(ids[0])["state"] == JobState.SUCCEEDED
    # A later start resumes nothing and publishes nothing more.
    again = JobManager(store, db, max_running=1).recover()
    assert again["resumed"] == [] and store.versions() == ["v1"]
    db.close()


def test_a_shutdown_that_stops_waiting_under_a_publish_publishes_once(planned_shard, tmp_path, monkeypatch):
    """The service's shutdown waits, then closes the database under a thread that is publishing:
    the version is committed, and the next start records it instead of publishing it again."""
    home = str(tmp_path / "home")
    job_id = f"job-{uuid.uuid4().hex[:12]}"
    _stage_shard(home, job_id, planned_shard)
    db = JobDB(tmp_path / "jobs.sqlite3")
    db.insert_job(job_id, SPEC.model_dump(), SPEC.sha256(), None)
    hold = Hold("publish:before_manifest")
    monkeypatch.setattr(factory.data.store, "failpoint", hold)
    store = open_store(home)
    mgr = JobManager(store, db, max_running=1)
    mgr.recover()
    assert hold.entered.wait(120)
    mgr.shutdown(timeout=0.2)  # gives up waiting: the thread is still inside the publish
    db.close()
    hold.gate.set()
    deadline = time.monotonic() + 30
    while mgr._threads and time.monotonic() < deadline:
        time.sleep(0.05)
    assert store.versions() == ["v1"]
    db2 = JobDB(tmp_path / "jobs.sqlite3")
    assert db2.existing(job_id)["state"] == JobState.RUNNING  # the update was lost with the database
    mgr2 = JobManager(store, db2, max_running=1)
    rec = mgr2.recover()
    assert rec["resumed"] == [] and rec["settled"] == [job_id]
    row = db2.existing(job_id)
    assert row["state"] == JobState.SUCCEEDED and row["version"] == "v1"
    assert store.versions() == ["v1"]
    with pytest.raises(CancelRefused, match="already published v1"):
        mgr2.cancel(job_id)
    db2.close()


def test_a_job_id_already_published_returns_its_version(planned_shard, tmp_path):
    """run_job on a job id whose version exists (its staging left behind by a crash after the
    commit) returns that version and publishes nothing."""
    home = str(tmp_path / "home")
    job_id = f"job-{uuid.uuid4().hex[:12]}"
    _stage_shard(home, job_id, planned_shard)
    first = workers.job.run_job(SPEC, home, job_id=job_id, clean=False)
    _stage_shard(home, job_id, planned_shard)  # what the crash left
    again = workers.job.run_job(SPEC, home, job_id=job_id, clean=False)
    assert again.already_published and again.version == first.version == "v1"
    assert open_store(home).versions() == ["v1"]
    assert not (Path(home) / "staging" / job_id).exists()


def test_a_cancel_at_each_stage_before_the_commit_publishes_nothing(planned_shard, tmp_path, monkeypatch):
    """In one process, for speed: a user's cancel arriving at each stage up to the commit."""
    home = str(tmp_path / "home")
    store = open_store(home)
    db = JobDB(tmp_path / "jobs.sqlite3")
    mgr = JobManager(store, db, max_running=1)
    for point in ["job:assemble", "job:layout", "job:views", "job:manifest", "job:publish"]:
        job_id = f"job-{uuid.uuid4().hex[:12]}"
        _stage_shard(home, job_id, planned_shard)
        monkeypatch.setattr(
            workers.job, "failpoint", lambda name, p=point, j=job_id: mgr.cancel(j) if name == p else None
        )
        db.insert_job(job_id, SPEC.model_dump(), SPEC.sha256(), None)
        mgr._start(job_id, SPEC)
        _wait_done(mgr)
        assert db.existing(job_id)["state"] == JobState.CANCELLED, point
        assert store.versions() == [], point
        assert not (Path(home) / "staging" / job_id).exists(), point
    db.close()


# --- bucket leases ------------------------------------------------------------------------------
def test_a_bucket_lease_is_taken_once_and_a_taken_over_job_stops(s3_server, monkeypatch):
    """Two owners of one job: the second is refused while the first renews; once the first stalls
    past its lease the second takes over with a conditional write, the first learns at its next
    renewal that it lost the job, and its cleanup leaves the new owner's shards alone."""
    monkeypatch.setenv("FACTORY_LEASE_SECONDS", "1")
    home = f"s3://factory-test/lease-{uuid.uuid4().hex[:10]}"
    store = open_store(home)
    job_id = f"job-{uuid.uuid4().hex[:12]}"
    first = store.create_staging(job_id)
    with pytest.raises(factory.data.format.StoreError, match="already running"):
        store.create_staging(job_id)  # the first renews every quarter lease: a live owner
    first._stop.set()  # the first stalls: no more renewals
    first._thread.join(5)
    second = store.create_staging(job_id)  # waits the lapsed lease out, then takes it over
    second.shards_dir.put(shard_name(0), b"the second owner's shard")
    first._renew()
    assert first.lost and "lost its lease" in first.lost
    with pytest.raises(factory.data.bucket.LeaseLost, match="lost its lease"):
        first.check_lease()  # what a commit checks before it creates the ref
    first.release(remove=True)
    assert second.shards_dir.get(shard_name(0)) == b"the second owner's shard"
    assert factory.data.bucket.lease_alive(store.bucket, job_id) == second.owner
    second.release(remove=True)
    assert factory.data.bucket.lease_alive(store.bucket, job_id) is None


def test_a_job_whose_lease_is_taken_over_fails_without_publishing(s3_server, planned_shard, monkeypatch):
    home = f"s3://factory-test/lease-{uuid.uuid4().hex[:10]}"
    job_id = f"job-{uuid.uuid4().hex[:12]}"
    _stage_shard(home, job_id, planned_shard)

    def taken_over(name):
        if name != "job:views":
            return
        # Another owner takes the job over while this one works. This owner renews every 0.1 s,
        # so a renewal can land between the read and the conditional write: read again and retry,
        # as a real second owner would.
        bucket = open_store(home).bucket
        for _ in range(100):
            lease = factory.data.bucket.read_lease(bucket, job_id)
            try:
                factory.data.bucket._write_lease(bucket, lease_key, "someone-else", lease.etag)
                return
            except factory.data.bucket.LeaseTaken:
                continue
        raise AssertionError("the takeover never won against the renewals")

    lease_key = open_store(home).bucket.key("staging", job_id, "lease.json")
    monkeypatch.setattr(workers.job, "failpoint", taken_over)
    monkeypatch.setenv("FACTORY_LEASE_SECONDS", "0.4")  # renewals every 0.1 s
    with pytest.raises(workers.errors.JobFailed, match="lost its lease"):
        workers.job.run_job(SPEC, home, job_id=job_id, clean=False)
    store = open_store(home)
    assert store.versions() == []
    assert factory.data.bucket.lease_alive(store.bucket, job_id) in ("someone-else", None)
    assert shard_name(0) in store.create_staging(job_id).shards_dir.names()  # not deleted by the loser


def test_a_succeeded_jobs_counters_are_its_manifests(planned_shard, tmp_path):
    """A resumed job whose staging holds a shard past the one it needs (finished out of order by
    a second worker): the live counters saw two attempts, the version took one, and the job's
    row says what the version says."""
    home = str(tmp_path / "home")
    job_id = f"job-{uuid.uuid4().hex[:12]}"
    _stage_shard(home, job_id, planned_shard)
    extra = tmp_path / "extra"
    run_shard(SPEC.model_dump_json(), 1, str(extra))
    st = open_store(home).create_staging(job_id)
    st.shards_dir.put(shard_name(1), (extra / shard_name(1)).read_bytes())
    st.release(remove=False)
    db = JobDB(tmp_path / "jobs.sqlite3")
    db.insert_job(job_id, SPEC.model_dump(), SPEC.sha256(), None)
    mgr = JobManager(open_store(home), db, max_running=1)
    mgr.recover()
    _wait_done(mgr)
    row = db.existing(job_id)
    man = load_manifest(open_store(home), row["version"])
    assert man.num_demos_attempted == 1
    assert (row["attempted"], row["accepted"], row["rejected"]) == (1, 1, 0)
    db.close()


def test_concurrent_renewals_of_one_lease_keep_it(s3_server, monkeypatch):
    """A commit's lease check runs beside the background renewal: renewals from several threads
    at once must not take the owner's own lease for someone else's."""
    monkeypatch.setenv("FACTORY_LEASE_SECONDS", "0.4")  # background renewals every 0.1 s
    store = open_store(f"s3://factory-test/renew-{uuid.uuid4().hex[:10]}")
    st = store.create_staging(f"job-{uuid.uuid4().hex[:12]}")

    def check():
        for _ in range(10):
            st.check_lease()

    threads = [threading.Thread(target=check) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert st.lost is None
    st.check_lease()
    st.release(remove=True)
