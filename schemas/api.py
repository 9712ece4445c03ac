"""Response models of the job service (what `/docs` shows)."""

from __future__ import annotations

import statistics
from typing import Any, Literal

from pydantic import BaseModel

from schemas.job import JobSpec, JobState
from schemas.manifest import Manifest


def _median(values: list[float]) -> float | None:
    return float(statistics.median(values)) if values else None


class Job(BaseModel):
    """A generation job and its progress."""

    id: str
    state: JobState
    spec: JobSpec
    created_at: float
    started_at: float | None = None
    finished_at: float | None = None
    attempted: int = 0
    accepted: int = 0
    rejected: int = 0
    # Finished attempts past the version's last demo (a shard that ran on): made, not counted.
    discarded: int = 0
    demos_per_minute: float = 0.0
    error: str | None = None
    version: str | None = None


class JobList(BaseModel):
    jobs: list[Job]


class JobEvent(BaseModel):
    id: int
    created_at: float
    type: str
    data: dict[str, Any]


class DatasetSummary(BaseModel):
    """One version's headline figures, straight from its manifest."""

    @classmethod
    def from_manifest(cls, man: Manifest) -> DatasetSummary:
        ent, rates = man.entropy, man.rates
        return cls(
            version=man.version,
            task=man.task,
            planner=man.planner,
            execution=man.execution,
            split=man.job.split if man.job is not None else None,
            derived_from=[x.version for x in man.lineage.sources] if man.lineage is not None else None,
            seed=man.seed,
            demos=man.num_demos,
            attempted=man.num_demos_attempted,
            episodes=man.num_episodes,
            steps=man.num_steps,
            plan_success=rates.plan_success,
            accepted=rates.accepted,
            execution_success=rates.execution_success,
            velocity_linear_entropy=ent.velocity_linear.mean,
            velocity_angular_entropy=ent.velocity_angular.mean,
            progress_entropy=ent.progress.entropy,
            progress_negative_fraction=ent.progress.negative_fraction,
            contact_segments=len(ent.progress.values),
            segments_per_demo_median=_median([d.num_segments for d in man.demos]),
            demo_seconds_median=_median([d.num_steps * man.dt for d in man.demos]),
            regrasp_entropy=ent.regrasp.mean,
            size_bytes=man.size_bytes,
            created_at=man.created_at,
        )

    version: str
    task: str
    planner: str
    execution: str
    split: str | None = None  # the job's data split (None: the task's own start and goal rule)
    derived_from: list[str] | None = None  # a derived version's sources (None: made by a job)
    seed: int
    demos: int
    attempted: int
    episodes: int
    steps: int
    plan_success: float
    accepted: float
    execution_success: float
    velocity_linear_entropy: float | None
    velocity_angular_entropy: float | None
    progress_entropy: float | None
    progress_negative_fraction: float | None
    contact_segments: int
    segments_per_demo_median: float | None
    demo_seconds_median: float | None
    regrasp_entropy: float | None
    size_bytes: int | None
    created_at: str


class DatasetList(BaseModel):
    datasets: list[DatasetSummary]
    unreadable: dict[str, str] = {}  # version -> why this code cannot read it (e.g. an older format)


class CatalogEntry(BaseModel):
    name: str
    summary: str
    planners: list[str] | None = None  # a task's: the planners that plan it (the first is a job's default)


class Catalog(BaseModel):
    """The registered tasks and planners: the names a JobSpec accepts."""

    tasks: list[CatalogEntry]
    planners: list[CatalogEntry]

    @classmethod
    def from_registries(cls) -> Catalog:
        from factory.planning.registry import PLANNERS
        from factory.tasks import TASKS

        return cls(
            tasks=[
                CatalogEntry(name=n, summary=TASKS.get(n).summary, planners=list(TASKS.get(n).planners)) for n in TASKS
            ],
            planners=[CatalogEntry(name=n, summary=PLANNERS.get(n).summary) for n in PLANNERS],
        )


class Trajectory(BaseModel):
    object_pose: list[list[float]]
    robot_q: list[list[float]]
    action: list[list[float]]
    episode_ends: list[int]  # relative to the demo's first sample
    episode_contact_end: list[int]


class DemoTrajectories(BaseModel):
    """One demo's executed and planned trajectories (its chunks in order)."""

    version: str
    demo: int
    seed: int
    dt: float
    executed: Trajectory
    planned: Trajectory


class Health(BaseModel):
    status: Literal["ok"]
    ray: dict[str, Any]
    home: str
