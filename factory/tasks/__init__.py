"""Task registry: each task's scene, goal, bounds and success test, looked up by name.

A task registers a builder (called on lookup, so importing the registry builds no scene) with a
one-line summary; everything that lists tasks (CLI choices, job-spec validation, the API's
errors, the dashboard) reads `TASKS`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from factory.registry import Registry
from factory.tasks.base import Task


@dataclass(frozen=True)
class TaskEntry:
    build: Callable[[], Task]
    summary: str


TASKS: Registry[TaskEntry] = Registry("task")


def _iiwa_bimanual() -> Task:
    from factory.tasks.iiwa_bimanual import make_task

    return make_task()


TASKS.register(
    "iiwa_bimanual", TaskEntry(_iiwa_bimanual, "two 3-link arms rotate a cylinder by 180 degrees on a table")
)


def get_task(name: str) -> Task:
    """The task called `name`; UnknownName (a ValueError) naming the known tasks otherwise."""
    return TASKS.get(name).build()
