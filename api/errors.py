"""The root of the errors the job service raises on purpose."""

from __future__ import annotations

from fastapi import HTTPException

from factory.data.format import BadDocument, StoreError, UnreadableFormat


class ApiError(Exception):
    """A job-service problem (token missing for a public bind, idempotency-key conflict, ...)."""


def store_http_error(e: StoreError) -> HTTPException:
    """409 for a version that exists but cannot be read here (format, damage, schema), else 404."""
    return HTTPException(409 if isinstance(e, UnreadableFormat | BadDocument) else 404, str(e))
