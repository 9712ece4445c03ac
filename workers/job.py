"""Run a generation job: shards scheduled on Ray (workers/schedule.py), the chosen demos assembled
into a version (workers/assemble.py) with its manifest (workers/manifest.py), then one atomic publish.

Determinism: shard k always holds attempts [k * shard_size, (k + 1) * shard_size) with seeds
spawned from the job seed, and the dataset takes the first `num_demos` accepted attempts in
attempt order. Workers only change how fast shards finish, never which demos are published,
so the data is byte-identical for any number of workers and after any retries.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from factory.data.bucket import LeaseLost
from factory.data.format import failpoint
from factory.data.store import open_store
from schemas.job import JobSpec, new_job_id
from schemas.manifest import Manifest, data_identity, identity_sha256, load_manifest, settings_of
from workers.assemble import assemble, write_version
from workers.errors import JobCancelled, JobFailed, StaleStaging
from workers.manifest import build_manifest, final_counts
from workers.schedule import Progress, schedule_shards, select_attempts
from workers.shard import shard_indices


class CancelToken(threading.Event):
    """Set to stop a job; `keep_staging=True` keeps its finished shards for a later resume
    (a service shutting down), otherwise the staging is removed (a user's cancel).

    A user's cancel (`request`) and the job's commit (`commit`) exclude each other: a cancel
    that comes first stops the commit, one that comes during or after it is refused with the
    version, so "cancelled" always means nothing was published."""

    keep_staging = False

    def __init__(self) -> None:
        super().__init__()
        self._commit = threading.Lock()
        self.version: str | None = None

    def request(self) -> str | None:
        """Cancel unless the job has committed; returns the committed version if it has."""
        with self._commit:
            if self.version is not None:
                return self.version
            self.set()
            return None

    def commit(self, publish: Callable[[], str]) -> str:
        """Run the publish unless the token is set (JobCancelled); records the version."""
        with self._commit:
            if self.is_set():
                raise JobCancelled("cancelled" if not self.keep_staging else "interrupted")
            self.version = publish()
            return self.version


def _stage(name: str, cancel: CancelToken | None, staging) -> None:
    """A point between the job's steps: fault injection, then the cancel and lease checks."""
    failpoint(f"job:{name}")
    if cancel is not None and cancel.is_set():
        raise JobCancelled("cancelled" if not cancel.keep_staging else "interrupted")
    lost = getattr(staging, "lost", None)
    if lost:
        raise JobFailed(lost)


@dataclass(frozen=True)
class JobResult:
    version: str
    manifest: Manifest
    progress: Progress
    already_published: bool = False  # an earlier run of the job id committed this version

    @property
    def counts(self) -> dict:
        return final_counts(self.manifest)


def _published(store, job_id: str, identity: dict, staging=None) -> JobResult | None:
    """The version an earlier run of this job id committed (a crash or shutdown between the
    commit and the job's state update), or None. A job id publishes at most once."""
    version = store.published_version(job_id)
    if version is None:
        return None
    man = load_manifest(store, version)
    if man.data_identity_sha256 != identity_sha256(identity):
        raise StaleStaging(f"job {job_id} already published {version} with a different job spec, settings or task")
    if staging is not None:
        staging.release(remove=True)
    else:
        store.discard_staging(job_id)
    progress = Progress(
        attempted=man.num_demos_attempted,
        accepted=man.num_demos,
        rejected=man.num_demos_attempted - man.num_demos,
        discarded=man.generation.discarded_attempts,
        made=man.num_demos_attempted + man.generation.discarded_attempts,
        resumed=man.num_demos_attempted + man.generation.discarded_attempts,
        target=man.job.num_demos if man.job is not None else man.num_demos,
    )
    return JobResult(version, man, progress, already_published=True)


def run_job(
    spec: JobSpec,
    home=None,
    job_id: str | None = None,
    on_progress: Callable[[Progress], None] | None = None,
    cancel: CancelToken | None = None,
    clean: bool = True,
) -> JobResult:
    """Generate and publish one dataset version; raises JobFailed / JobCancelled, publishing nothing.

    A `job_id` whose staging holds finished shards resumes from them; one that is already
    published returns its version (`already_published`) instead of publishing again. `clean`
    first removes staging that no live process owns (the service does this itself, keeping jobs
    it resumes).
    """
    from factory.tasks import get_task

    task = get_task(spec.task)
    settings = settings_of(task, spec.planner, spec.execution)
    identity = data_identity(spec, settings, task)
    store = open_store(home)
    if clean:
        store.clean_staging(keep={job_id} if job_id else set())  # never the staging this job resumes
    job_id = job_id or new_job_id()
    if (done_before := _published(store, job_id, identity)) is not None:
        return done_before
    staging = store.create_staging(job_id)
    # Resume only shards made with the same spec, settings and task (a code change to a default
    # would otherwise mix two kinds of demos in one version). Staging that is not this job's is
    # left as it is: the job id may simply be the wrong one.
    stale = None
    found = staging.read_identity()
    if found is not None:
        if found != identity:
            stale = f"staging of job {job_id} was made with a different job spec, settings or task"
    elif shard_indices(staging.shards_dir):
        stale = f"staging of job {job_id} has shards of unknown settings (no identity.json)"
    if stale:
        staging.release(remove=False)
        raise StaleStaging(stale)
    # Between the check above and taking the staging another run may have committed the job.
    if (done_before := _published(store, job_id, identity, staging)) is not None:
        return done_before
    published = False
    try:
        staging.write_identity(identity)
        t0 = time.monotonic()
        progress = Progress(target=spec.num_demos)
        stage = lambda name: _stage(name, cancel, staging)  # noqa: E731
        done = schedule_shards(spec, staging, progress, on_progress, cancel, stage, t0, store.local)
        _stage("assemble", cancel, staging)
        taken, attempted = select_attempts(spec, done)
        layout = assemble(spec, staging, taken)
        manifest = write_version(
            staging,
            task,
            layout,
            [s["attempt"] for s in taken],
            lambda: build_manifest(
                spec,
                task,
                settings,
                layout,
                taken,
                attempted,
                job_id,
                time.monotonic() - t0,
                progress,
            ),
            stage,
        )
        _stage("publish", cancel, staging)

        def publish() -> str:
            try:
                return store.publish(staging, manifest)
            except LeaseLost as e:  # another owner runs the job now: it publishes, not this one
                raise JobFailed(str(e)) from None

        version = cancel.commit(publish) if cancel is not None else publish()
        published = True
        return JobResult(version, load_manifest(store, version), progress)
    except KeyboardInterrupt as e:
        if cancel is not None:
            cancel.set()  # a token that keeps staging keeps it on Ctrl-C as on a shutdown
        raise JobCancelled("interrupted") from e
    finally:
        # A service shutting down keeps the job's shards for its next start; a user's cancel,
        # a failure and a publish remove them.
        keep = not published and cancel is not None and cancel.is_set() and cancel.keep_staging
        staging.release(remove=not keep)
