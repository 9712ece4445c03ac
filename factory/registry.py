"""Name -> object registries (the one place each task and each planner is named), and settings
dataclasses with a task's overrides applied.

CLI choices, job-spec validation, API errors and the dashboard all read their lists from a
registry, so adding a task or a planner is one `register` call next to its code.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping
from typing import Any, Generic, TypeVar

from factory.errors import FactoryError

T = TypeVar("T")


class UnknownName(FactoryError, ValueError):
    """A name no registry entry has; the message lists the known names."""


class Registry(Generic[T]):
    """Entries of one kind ("task", "planner") by name, in registration order."""

    def __init__(self, kind: str):
        self.kind = kind
        self._items: dict[str, T] = {}

    def register(self, name: str, item: T) -> T:
        if name in self._items:
            raise ValueError(f"{self.kind} {name!r} is already registered")
        self._items[name] = item
        return item

    def get(self, name: str) -> T:
        """The entry called `name`; UnknownName naming the known entries otherwise."""
        try:
            return self._items[name]
        except (KeyError, TypeError):
            raise UnknownName(f"unknown {self.kind} {name!r}; known {self.kind}s: {', '.join(self._items)}") from None

    def names(self) -> tuple[str, ...]:
        return tuple(self._items)

    def __contains__(self, name: object) -> bool:
        return name in self._items

    def __iter__(self) -> Iterator[str]:
        return iter(self._items)


def overridden(settings: T, overrides: Mapping[str, Any] | None) -> T:
    """A frozen settings dataclass with `overrides` applied: a field whose value is a dataclass
    takes a nested mapping (only the named fields change) or a whole dataclass. How a task states
    the settings a planner should use on it as plain data, without importing the planner."""
    if not overrides:
        return settings
    names = {f.name for f in dataclasses.fields(settings)}  # type: ignore[arg-type]
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise FactoryError(f"{type(settings).__name__} has no setting {', '.join(unknown)}")
    changes = {}
    for k, v in overrides.items():
        cur = getattr(settings, k)
        nested = dataclasses.is_dataclass(cur) and isinstance(v, Mapping)
        changes[k] = overridden(cur, v) if nested else v
    return dataclasses.replace(settings, **changes)  # type: ignore[type-var]
