"""Planner registry: one call signature for every planner, looked up by name.

A planner is a function (contact model, task, start configuration, random generator, settings)
-> Plan, with a frozen dataclass of settings whose defaults are what a job uses. The settings
are recorded in each dataset's manifest and are part of its data identity.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from factory.contact import ContactModel
from factory.planning.greedy import GreedyConfig, greedy_search
from factory.planning.plan import Plan
from factory.planning.roadmap import RoadmapConfig, execution_regrasp, roadmap_plan
from factory.planning.rrt import RRTConfig, contact_rrt
from factory.registry import Registry, overridden
from factory.tasks.base import Task


class Planner(Protocol):
    def __call__(self, cm: ContactModel, task: Task, q0: np.ndarray, rng: np.random.Generator, cfg: Any, /) -> Plan: ...


@dataclass(frozen=True)
class PlannerEntry:
    plan: Planner
    config_type: type  # a frozen dataclass; `config_type()` is the default the factory uses
    summary: str
    # How a whole plan run without resets regrasps (factory.sim.rollout.execute_without_resets):
    # (cm, task, cfg) -> a callable (executed object pose, planned grasp joints) -> joints, or
    # None: the planned joints as they are.
    execution_regrasp: Callable[..., Any] | None = None
    # Whether such a run plans again from the simulator's state at each boundary the plan marks
    # in `Plan.info["boundaries"]` (factory.sim.replan).
    replans_without_resets: bool = False

    def config(self, cfg: Any = None) -> Any:
        """`cfg`, or the default settings; TypeError when `cfg` belongs to another planner."""
        if cfg is None:
            return self.config_type()
        if not isinstance(cfg, self.config_type):
            raise TypeError(f"expected {self.config_type.__name__}, got {type(cfg).__name__}")
        return cfg


PLANNERS: Registry[PlannerEntry] = Registry("planner")
PLANNERS.register(
    "greedy",
    PlannerEntry(
        greedy_search, GreedyConfig, "Greedy Search: push toward the goal until stuck, then regrasp (low entropy)"
    ),
)
PLANNERS.register(
    "rrt", PlannerEntry(contact_rrt, RRTConfig, "Contact-RRT: a tree over sampled subgoals (high entropy)")
)


PLANNERS.register(
    "roadmap",
    PlannerEntry(
        roadmap_plan,
        RoadmapConfig,
        "Roadmap: shortest paths of pre-computed primitives between canonical cube orientations (AllegroHand)",
        execution_regrasp,
        replans_without_resets=True,
    ),
)


def task_settings(task: Task, planner: str, cfg: Any = None) -> Any:
    """The settings `planner` runs with on `task` before preparation: `cfg` if given, else the
    registry's defaults with the task's own overrides (Task.planner_settings)."""
    entry = PLANNERS.get(planner)
    if cfg is not None:
        return entry.config(cfg)
    return overridden(entry.config_type(), task.planner_settings.get(planner))
