"""The service's job runner: one thread per job drives `workers.job.run_job` on the shared Ray,
recording state and progress in SQLite; restart recovery and cancellation live here."""

from __future__ import annotations

import logging
import threading
import time

from api.db import JobDB
from factory.store import DatasetStore
from schemas.job import TERMINAL_STATES, JobSpec, JobState, new_job_id
from workers.job import CancelToken, JobCancelled, JobFailed, run_job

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
        """After a restart: resume running and queued jobs, remove staging nobody will use."""
        pending = self.db.in_states((JobState.QUEUED, JobState.RUNNING))
        removed = self.store.clean_staging(keep={j["id"] for j in pending})
        for job in pending:
            if job["state"] == JobState.RUNNING:
                self.db.add_event(job["id"], "resumed", {"note": "service restarted; resuming from finished shards"})
            self._start(job["id"], JobSpec.model_validate(job["spec"]))
        return {"resumed": [j["id"] for j in pending], "staging_removed": removed}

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
        """Cancel a queued or running job (a no-op on a finished one); returns the job."""
        with self._lock:
            token = self._cancel.get(job_id)
        if token is not None:
            token.set()
        # A queued job is cancelled at once; a running one when its thread sees the token.
        self.db.update(
            job_id, event="state", expect=(JobState.QUEUED,), state=JobState.CANCELLED, finished_at=time.time()
        )
        return self.db.existing(job_id)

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
                    return
            if token.is_set() or self._stopping:
                return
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
                    demos_per_minute=round(p.demos_per_minute, 3),
                )

            try:
                res = run_job(spec, self.store.home, job_id=job_id, on_progress=progress, cancel=token, clean=False)
            except JobCancelled:
                if not (self._stopping and token.keep_staging):
                    self.db.update(job_id, event="state", state=JobState.CANCELLED, finished_at=time.time())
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
                p = res.progress
                self.db.update(
                    job_id,
                    event="state",
                    state=JobState.SUCCEEDED,
                    version=res.version,
                    attempted=p.attempted,
                    accepted=p.accepted,
                    rejected=p.rejected,
                    demos_per_minute=res.manifest.generation.demos_per_minute or 0.0,
                    finished_at=time.time(),
                )
        finally:
            if acquired:
                self._slots.release()
            with self._lock:
                self._cancel.pop(job_id, None)
                self._threads.pop(job_id, None)


def is_terminal(job: dict) -> bool:
    return job["state"] in TERMINAL_STATES
