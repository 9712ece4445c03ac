"""Task registry: scene specs plus goals, bounds and success tests."""

from __future__ import annotations

from factory.tasks.base import Task

TASKS = ("iiwa_bimanual",)


def get_task(name: str) -> Task:
    """The task called `name`; raises ValueError naming the known tasks otherwise."""
    if name == "iiwa_bimanual":
        from factory.tasks.iiwa_bimanual import make_task

        return make_task()
    raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}")
