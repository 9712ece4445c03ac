"""The one bearer-token guard of the job service and the policy server, and the loopback rule.

A server bound to loopback may run without a token; one that listens beyond it refuses to start
without one. With a token set, every guarded route (HTTP or WebSocket) needs
`Authorization: Bearer <token>`, compared in constant time.
"""

from __future__ import annotations

import ipaddress
import os
import secrets
from typing import Annotated

from fastapi import Header, HTTPException

from api.errors import ApiError


class TokenRequired(ApiError, RuntimeError):
    """A server asked to listen beyond loopback without a token."""


def is_loopback(host: str) -> bool:
    """True for localhost and loopback addresses (binding there needs no token)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class TokenGuard:
    """The token a server was given (argument, else the environment variable `env`)."""

    def __init__(self, host: str, token: str | None, env: str):
        self.token = token or os.environ.get(env) or None
        if not is_loopback(host) and not self.token:
            raise TokenRequired(f"binding to {host} needs a bearer token: set {env}")

    def ok(self, authorization: str | None) -> bool:
        """Whether an `Authorization` header carries `Bearer <token>` (always true with no token)."""
        if self.token is None:
            return True
        given = authorization[7:] if authorization and authorization.startswith("Bearer ") else ""
        return secrets.compare_digest(given.encode(), self.token.encode())

    def __call__(self, authorization: Annotated[str | None, Header()] = None) -> None:
        """The FastAPI dependency: 401 with a Bearer challenge unless the header is right."""
        if not self.ok(authorization):
            raise HTTPException(401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"})
