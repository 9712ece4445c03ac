"""The root of the errors the job runner raises on purpose."""

from __future__ import annotations


class WorkerError(Exception):
    """A generation job did not publish (failed, cancelled, or its staging belongs to another job)."""
