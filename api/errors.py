"""The root of the errors the job service raises on purpose."""

from __future__ import annotations


class ApiError(Exception):
    """A job-service problem (token missing for a public bind, idempotency-key conflict, ...)."""
