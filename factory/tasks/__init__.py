"""Task registry: each task's scene, goal, bounds and success test, looked up by name. Tasks import
contact (the scene) and the base modules, never a planner: what a planner needs of a task is data.

A task registers a builder (called on lookup, so importing the registry builds no scene) with a
one-line summary; everything that lists tasks (CLI choices, job-spec validation, the API's
errors, the dashboard) reads `TASKS`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from factory.errors import FactoryError
from factory.registry import Registry
from factory.tasks.base import Task


@dataclass(frozen=True)
class TaskEntry:
    build: Callable[[], Task]
    summary: str
    planners: tuple[str, ...]  # the planners that plan this task, by registry name
    # Whether the task draws each demo's goal (its built task has a goal sampler), which is what
    # the paper's data splits (JobSpec.split, Task.sample_episode) need; known without building it.
    per_demo_goals: bool = False


TASKS: Registry[TaskEntry] = Registry("task")


def _iiwa_bimanual() -> Task:
    from factory.tasks.iiwa_bimanual import make_task

    return make_task()


TASKS.register(
    "iiwa_bimanual",
    TaskEntry(_iiwa_bimanual, "two 3-link arms rotate a cylinder by 180 degrees on a table", ("greedy", "rrt")),
)


def _allegro(name: str, goal_sampler: str | None = None) -> Callable[[], Task]:
    def build() -> Task:
        from factory.tasks.allegro_hand import make_task

        return make_task(name, goal_sampler)

    return build


TASKS.register(
    "allegro_hand_yaw",
    TaskEntry(
        _allegro("allegro_hand_yaw"),
        "a 16-joint Allegro hand turns a 6 cm cube on its palm by 180 degrees",
        ("greedy", "rrt", "roadmap"),
    ),
)
TASKS.register(
    "allegro_hand_easy",
    TaskEntry(
        _allegro("allegro_hand_easy", "easy"),
        "the Allegro hand turns the cube to a canonical orientation within 45 degrees of yaw (goal per demo)",
        ("roadmap",),
        per_demo_goals=True,
    ),
)
TASKS.register(
    "allegro_hand_hard",
    TaskEntry(
        _allegro("allegro_hand_hard", "hard"),
        "the Allegro hand turns the cube to a uniformly random orientation",
        ("roadmap",),
        per_demo_goals=True,
    ),
)


class UnsupportedPair(FactoryError, ValueError):
    """A planner that does not plan the task asked for."""


def check_pair(task: str, planner: str) -> None:
    """UnsupportedPair unless `planner` plans `task` (both registered names)."""
    entry = TASKS.get(task)
    if planner not in entry.planners:
        known = ", ".join(entry.planners) if entry.planners else "none yet"
        raise UnsupportedPair(f"planner {planner!r} does not plan task {task!r}; planners for {task}: {known}")


class UnsupportedSplit(FactoryError, ValueError):
    """A data split asked of a task that draws no per-demo goal."""


def check_split(task: str, split: str | None) -> None:
    """UnsupportedSplit unless `split` is None or `task` (a registered name) draws each demo's goal."""
    if split is not None and not TASKS.get(task).per_demo_goals:
        with_goals = ", ".join(n for n in TASKS.names() if TASKS.get(n).per_demo_goals)
        raise UnsupportedSplit(
            f"task {task!r} has a fixed goal, so no data split {split!r}; the splits apply to {with_goals}"
        )


def get_task(name: str) -> Task:
    """The task called `name`; UnknownName (a ValueError) naming the known tasks otherwise."""
    return TASKS.get(name).build()
