"""The root of every error the core raises on purpose; callers catch `FactoryError` for all of them."""

from __future__ import annotations


class FactoryError(Exception):
    """A problem in the core (bad input, unknown name, store refusal) that a user can act on."""
