"""The service's job runner: one thread per job drives `workers.job.run_job` on the shared Ray,
recording state and progress in SQLite; restart recovery and cancellation live here."""

from __future__ import annotations

import logging
import sqlite3
import threading
import time

from api.db import JobDB
from factory.data.format import DatasetStore, failpoint
from schemas.job import TERMINAL_STATES, JobSpec, JobState, new_job_id
from schemas.manifest import load_manifest
from workers.errors import CancelRefused, JobCancelled, JobFailed
from workers.job import CancelToken, JobResult, run_job
from workers.manifest import final_counts

__all__ = ["CancelRefused", "JobManager", "is_terminal"]

CANCEL_EVENT = "cancel_requested"  # recorded before a cancel takes effect, so a restart honours it

log = logging.getLogger("factory.api")


class JobManager:
    """Starts, tracks, cancels and resumes jobs; at most `max_running` run at once."""

    def __init__(self, store: DatasetStore, db: JobDB, max_running: int = 4):
        self.store = store
        self.db = db
        self._slots = threading.Semaphore(max_running)
        self._cancel: dict[str, CancelToken] = {}
        self._threads: dict[str, threading.Thread] = {}
        self._lock = threading.Lock()
        self._stopping = False

    # --- lifecycle ---------------------------------------------------------------------------
    def recover(self) -> dict:
        """After a restart: settle jobs an earlier run already published or a user cancelled,
        resume the other running and queued jobs, remove staging nobody will use."""
        pending = self.db.in_states((JobState.QUEUED, JobState.RUNNING))
        resumed, settled = [], []
        for job in pending:
            version = self.store.published_version(job["id"])
            if version is not None:  # committed before the crash, recorded only now
                self._succeeded(
                    job["id"],
                    version,
                    final_counts(load_manifest(self.store, version)),
                    note="published before the restart",
                )
                settled.append(job["id"])
            elif self.db.has_event(job["id"], CANCEL_EVENT):  # cancelled, then the service stopped
                self.db.update(job["id"], event="state", state=JobState.CANCELLED, finished_at=time.time())
                settled.append(job["id"])
            else:
                resumed.append(job)
        removed = self.store.clean_staging(keep={j["id"] for j in resumed})
        for job_id in settled:  # staging a dead owner's fresh lease still holds (a bucket home)
            self._track(job_id, threading.Thread(target=self._discard, args=(job_id,), name=f"discard-{job_id}"))
        for job in resumed:
            if job["state"] == JobState.RUNNING:
                self.db.add_event(job["id"], "resumed", {"note": "service restarted; resuming from finished shards"})
            self._start(job["id"], JobSpec.model_validate(job["spec"]))
        return {"resumed": [j["id"] for j in resumed], "settled": settled, "staging_removed": removed}

    def _track(self, job_id: str, th: threading.Thread) -> None:
        with self._lock:
            self._threads[job_id] = th
        th.daemon = True
        th.start()

    def _discard(self, job_id: str) -> None:
        try:
            self.store.discard_staging(job_id, wait=True)
        except Exception:  # collected by the next start or by gc
            log.exception("job %s: could not remove its staging", job_id)
        finally:
            with self._lock:
                self._threads.pop(job_id, None)

    def _succeeded(self, job_id: str, version: str, counts: dict, note: str | None = None) -> None:
        if note:
            self.db.add_event(job_id, "note", {"note": note, "version": version})
        self.db.update(
            job_id, event="state", state=JobState.SUCCEEDED, version=version, finished_at=time.time(), **counts
        )

    def shutdown(self, timeout: float = 30.0) -> None:
        """Stop every job thread but keep running jobs' shards, so the next start resumes them."""
        self._stopping = True
        with self._lock:
            tokens = list(self._cancel.values())
            threads = list(self._threads.values())
        for t in tokens:
            t.keep_staging = True
            t.set()
        deadline = time.monotonic() + timeout
        for th in threads:
            th.join(max(0.0, deadline - time.monotonic()))

    # --- requests ----------------------------------------------------------------------------
    def submit(self, spec: JobSpec, key: str | None = None) -> tuple[dict, bool]:
        job_id = new_job_id()
        job, created = self.db.insert_job(job_id, spec.model_dump(), spec.sha256(), key)
        if created:
            self._start(job_id, spec)
        return job, created

    def cancel(self, job_id: str) -> dict:
        """Cancel a queued or running job; returns the job (a finished one unchanged).

        CancelRefused once the job has committed its version (a cancel that arrives while it
        commits waits for the commit). Before that the cancel is recorded first, so a job
        that the service was killed under is not resumed by the next start."""
        job = self.db.existing(job_id)
        if job["state"] == JobState.SUCCEEDED:
            raise CancelRefused(job_id, job["version"])
        if job["state"] in TERMINAL_STATES:
            return job
        self.db.add_event(job_id, CANCEL_EVENT, {})
        with self._lock:
            token = self._cancel.get(job_id)
        if token is not None and (version := token.request()) is not None:
            raise CancelRefused(job_id, version)
        # A queued job is cancelled at once; a running one when its thread sees the token.
        self.db.update(
            job_id, event="state", expect=(JobState.QUEUED,), state=JobState.CANCELLED, finished_at=time.time()
        )
        if token is None:  # no thread will see it (a row left RUNNING by nothing live)
            self._cancelled(job_id, wait=False)
        return self.db.existing(job_id)

    def _cancelled(self, job_id: str, wait: bool = True) -> None:
        """The job ends CANCELLED (whatever it was before a terminal state) and its staging goes."""
        self.db.update(
            job_id,
            event="state",
            expect=(JobState.QUEUED, JobState.RUNNING),
            state=JobState.CANCELLED,
            finished_at=time.time(),
        )
        try:
            self.store.discard_staging(job_id, wait=wait)
        except Exception:  # the staging is collected at the next start or by gc
            log.exception("job %s: could not remove its staging", job_id)

    def wait(self, job_id: str, timeout: float) -> dict:
        th = self._threads.get(job_id)
        if th is not None:
            th.join(timeout)
        return self.db.existing(job_id)

    # --- the job thread ----------------------------------------------------------------------
    def _start(self, job_id: str, spec: JobSpec) -> None:
        token = CancelToken()
        th = threading.Thread(target=self._run, args=(job_id, spec, token), name=job_id, daemon=True)
        with self._lock:
            self._cancel[job_id] = token
            self._threads[job_id] = th
        th.start()

    def _run(self, job_id: str, spec: JobSpec, token: CancelToken) -> None:
        acquired = False
        try:
            # Wait for a free slot, but stay responsive to cancel and shutdown while queued.
            while not (acquired := self._slots.acquire(timeout=0.25)):
                if token.is_set() or self._stopping:
                    break
            if token.is_set() and not token.keep_staging:
                self._cancelled(job_id)  # a user's cancel while it waited (queued or resumed)
                return
            if not acquired or token.is_set() or self._stopping:
                return  # shutting down: a running job resumes at the next start
            if not self.db.update(
                job_id,
                event="state",
                expect=(JobState.QUEUED, JobState.RUNNING),
                state=JobState.RUNNING,
                started_at=time.time(),
            ):
                return  # cancelled while queued

            def progress(p):
                self.db.update(
                    job_id,
                    event="progress",
                    attempted=p.attempted,
                    accepted=p.accepted,
                    rejected=p.rejected,
                    discarded=p.discarded,
                    demos_per_minute=round(p.demos_per_minute, 3),
                )

            try:
                res = run_job(spec, self.store.home, job_id=job_id, on_progress=progress, cancel=token, clean=False)
            except JobCancelled:
                if not token.keep_staging:
                    self._cancelled(job_id)
            except JobFailed as e:
                self.db.update(job_id, event="state", state=JobState.FAILED, error=str(e), finished_at=time.time())
            except Exception as e:  # anything else: the job fails with the reason, the service stays up
                log.exception("job %s failed", job_id)
                self.db.update(
                    job_id,
                    event="state",
                    state=JobState.FAILED,
                    error=f"{type(e).__name__}: {e}",
                    finished_at=time.time(),
                )
            else:
                failpoint("job:after_publish")
                self._record(job_id, res)
        finally:
            if acquired:
                self._slots.release()
            with self._lock:
                self._cancel.pop(job_id, None)
                self._threads.pop(job_id, None)

    def _record(self, job_id: str, res: JobResult) -> None:
        """SUCCEEDED with the version and the manifest's counters (the live ones' last values)."""
        counts = res.counts
        note = "published by an earlier run of the job" if res.already_published else None
        try:
            self._succeeded(job_id, res.version, counts, note=note)
        except sqlite3.ProgrammingError:
            # The database closed under this thread (a shutdown that stopped waiting): the next
            # start finds the version by its job id and records it then.
            log.warning("job %s published %s after the job database closed", job_id, res.version)


def is_terminal(job: dict) -> bool:
    return job["state"] in TERMINAL_STATES
