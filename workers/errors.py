"""The root of the errors the job runner raises on purpose."""

from __future__ import annotations


class WorkerError(Exception):
    """A generation job did not publish (failed, cancelled, or its staging belongs to another job)."""


class JobFailed(WorkerError):
    """The job ended without publishing (cap reached, shard error); the message says why."""


class JobCancelled(WorkerError):
    """The job was cancelled or interrupted; nothing was published."""


class StaleStaging(WorkerError):
    """A job id's staging holds shards of a different spec or settings."""


class CancelRefused(WorkerError):
    """The job has passed its commit point: its version exists and a cancel cannot undo it."""

    def __init__(self, job_id: str, version: str):
        super().__init__(f"job {job_id} has already published {version}; a published version is not withdrawn")
        self.version = version
