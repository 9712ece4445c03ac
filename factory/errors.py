"""The root of every error the core raises on purpose; callers catch `FactoryError` for all of them."""

from __future__ import annotations


class FactoryError(Exception):
    """A problem in the core (bad input, unknown name, store refusal) that a user can act on."""


class BadConfig(FactoryError, ValueError):
    """A settings dataclass built with values outside its constraints."""


def require_positive(cfg: object, *names: str) -> None:
    """BadConfig unless each named field of `cfg` is > 0 (for settings' __post_init__)."""
    for name in names:
        value = getattr(cfg, name)
        if not value > 0:
            raise BadConfig(f"{type(cfg).__name__}.{name} must be positive, got {value!r}")


def require_fraction(cfg: object, *names: str) -> None:
    """BadConfig unless each named field of `cfg` lies in [0, 1]."""
    for name in names:
        value = getattr(cfg, name)
        if not 0.0 <= value <= 1.0:
            raise BadConfig(f"{type(cfg).__name__}.{name} must be in [0, 1], got {value!r}")
