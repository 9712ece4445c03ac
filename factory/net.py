"""Network guards shared by the job service and the policy server: loopback test and bearer tokens."""

from __future__ import annotations

import ipaddress
import secrets


def is_loopback(host: str) -> bool:
    """True for localhost and loopback addresses (binding there needs no token)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def bearer_ok(authorization: str | None, token: str | None) -> bool:
    """Whether an `Authorization` header carries `Bearer <token>` (always true when no token is set)."""
    if token is None:
        return True
    given = authorization[7:] if authorization and authorization.startswith("Bearer ") else ""
    return secrets.compare_digest(given.encode(), token.encode())
