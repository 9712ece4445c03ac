"""The job spec: what a user asks the factory to generate (CLI flags and `POST /jobs` bodies)."""

from __future__ import annotations

import hashlib
import json
import uuid
from enum import StrEnum
from typing import Annotated, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from factory.planning.registry import PLANNERS
from factory.registry import Registry
from factory.sim.rollout import EXECUTION_MODES
from factory.tasks import TASKS, check_pair, check_split, get_task
from factory.tasks.base import Split

MAX_DEMOS = 100_000
MAX_WORKERS = 256
MAX_STARTS = 10_000
JOB_ID_PATTERN = r"^job-[0-9a-f]{12}$"
# Seeds travel in JSON (job specs, manifests, API answers), whose numbers are exact only up to
# 2^53 in most clients: job seeds and the demo seeds spawned from them stay below it.
SEED_BITS = 53
DEMO_SEED_BITS = SEED_BITS  # the one job-id format, for the CLI and the service alike


def check_starts(task, starts) -> None:
    """ValueError naming the first start that does not fit the task: its size (an object pose, or
    a pose and the robot's joints), the pose bounds, the joint limits."""
    n_pose = task.pose_size
    lower, upper = task.scene.joint_limits()
    n_full = n_pose + len(lower)
    for i, s in enumerate(starts):
        x = np.asarray(s, float)
        if len(x) not in (n_pose, n_full):
            raise ValueError(
                f"starts[{i}] has {len(x)} numbers; a {task.name} start is an object pose ({n_pose}) "
                f"or a pose and the robot's joints ({n_full})"
            )
        if not np.all(np.isfinite(x)):
            raise ValueError(f"starts[{i}] is not finite")
        if not task.within_bounds(x[:n_pose]):
            raise ValueError(
                f"starts[{i}]: the object pose {np.round(x[:n_pose], 4).tolist()} lies outside the task's pose "
                f"bounds [{np.round(task.pose_lb, 4).tolist()}, {np.round(task.pose_ub, 4).tolist()}]"
            )
        q = x[n_pose:]
        if len(q) and np.any((q < lower - 1e-9) | (q > upper + 1e-9)):
            k = int(np.flatnonzero((q < lower - 1e-9) | (q > upper + 1e-9))[0])
            raise ValueError(f"starts[{i}]: joint {k} = {q[k]:.4f} lies outside [{lower[k]:.4f}, {upper[k]:.4f}]")


def new_job_id() -> str:
    return f"job-{uuid.uuid4().hex[:12]}"


class JobState(StrEnum):
    """A job's life: queued -> running -> one of the terminal states."""

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


TERMINAL_STATES = frozenset({JobState.SUCCEEDED, JobState.FAILED, JobState.CANCELLED})


def _registered(registry: Registry):
    """A validator: the value must name an entry of `registry` (the message lists them)."""

    def check(name: str) -> str:
        if name not in registry:
            raise ValueError(f"unknown {registry.kind} {name!r}; known {registry.kind}s: {', '.join(registry.names())}")
        return name

    return AfterValidator(check)


# Strings checked against the registries; the JSON schema (the API's /docs) lists the names.
TaskName = Annotated[str, _registered(TASKS), Field(json_schema_extra={"enum": list(TASKS.names())})]
PlannerName = Annotated[str, _registered(PLANNERS), Field(json_schema_extra={"enum": list(PLANNERS.names())})]
ExecutionMode = Literal[EXECUTION_MODES]  # type: ignore[valid-type]
NoResetMode = Literal["off", "record", "require"]


class JobSpec(BaseModel):
    """A dataset generation job; every field is recorded in the published manifest."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    task: TaskName = "iiwa_bimanual"
    planner: PlannerName = Field(default="greedy", validate_default=True)
    execution: ExecutionMode = Field(
        default="closed-loop", description="how plans are executed in MuJoCo (part of the data's identity)"
    )
    split: Split | None = Field(
        default=None,
        description="the paper's data split of a task with per-demo goals (allegro_hand_easy, allegro_hand_hard): "
        "main, adjustment or adjustment-uniform; none: the task's own start and goal rule (part of the data's "
        "identity when set)",
    )
    no_reset: NoResetMode | None = Field(
        default=None,
        description="also run each whole plan once in MuJoCo without resets: off; record (its outcome in each "
        "demo's record); require (record, and accept only demos whose whole plan met the goal so, part of the "
        "data's identity). None: record for the roadmap planner (the hand's chained primitives are where "
        "chunked and whole executions differ), off otherwise",
    )
    num_demos: int = Field(ge=1, le=MAX_DEMOS, description="accepted demos to publish")
    starts: list[list[float]] | None = Field(
        default=None,
        max_length=MAX_STARTS,
        description="explicit start states instead of the task's start sampler: attempt j starts from "
        "starts[j mod len(starts)]; each an object pose (the arms at their park pose) or an "
        "object pose and the robot's joints (a closed-loop state); recorded per demo (part of the data's "
        "identity when set)",
    )
    # JSON numbers are exact only up to 2^53: above it a client's float rounding can push a valid seed
    # past the bound (the fuzz test found 2^63 - 1 arriving as 2^63).
    seed: int = Field(default=0, ge=0, le=2**SEED_BITS - 1)
    workers: int = Field(default=2, ge=1, le=MAX_WORKERS, description="shards run at once")
    shard_size: int = Field(
        default=2, ge=1, le=1000, description="demo attempts per shard (part of the data's identity)"
    )
    max_attempts_factor: float = Field(
        default=3.0, ge=1.0, le=100.0, description="give up after num_demos x this many attempts"
    )
    name: str | None = Field(default=None, max_length=64, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    notes: str | None = Field(default=None, max_length=2000)

    @model_validator(mode="before")
    @classmethod
    def _default_planner(cls, data):
        """No planner given: the task's first (greedy for IiwaBimanual, rrt for AllegroHand-Yaw)."""
        if isinstance(data, dict) and data.get("planner") is None and data.get("task") in TASKS:
            planners = TASKS.get(data["task"]).planners
            if planners:
                data = {**data, "planner": planners[0]}
        return data

    @field_validator("planner")
    @classmethod
    def _plans_the_task(cls, planner: str, info: ValidationInfo) -> str:
        task = info.data.get("task")
        if task is not None:  # (an unknown task has its own error)
            check_pair(task, planner)
        return planner

    @field_validator("split")
    @classmethod
    def _task_has_splits(cls, split: str | None, info: ValidationInfo) -> str | None:
        task = info.data.get("task")
        if task is not None:  # (an unknown task has its own error)
            check_split(task, split)
        return split

    @field_validator("starts")
    @classmethod
    def _starts_fit_the_task(cls, starts: list[list[float]] | None, info: ValidationInfo):
        task_name = info.data.get("task")
        if starts is None or task_name is None:
            return starts
        if info.data.get("split") is not None:
            raise ValueError("a job with explicit starts has no split (a split draws its own starts and goals)")
        check_starts(get_task(task_name), starts)
        return starts

    @property
    def max_attempts(self) -> int:
        return max(self.num_demos, int(round(self.num_demos * self.max_attempts_factor)))

    def data_identity(self) -> dict:
        """The spec's fields that determine the published bytes (not how many workers made them);
        schemas.manifest.data_identity adds the settings and the task."""
        fields = ("task", "planner", "execution", "num_demos", "seed", "shard_size")
        # The demo-seed width is part of the seed rule: shards made under another rule differ.
        identity = {k: v for k, v in self.model_dump().items() if k in fields} | {"demo_seed_bits": DEMO_SEED_BITS}
        # A split or starts only when set: the identity of every job without them is what it was before.
        if self.split is not None:
            identity |= {"split": self.split}
        if self.starts is not None:
            identity |= {"starts": self.starts}
        if self.no_reset_mode == "require":  # which demos are accepted; "record" adds to the records only
            identity |= {"no_reset": "require"}
        return identity

    @property
    def no_reset_mode(self) -> str:
        """`no_reset`, or its default: record for the roadmap planner, off otherwise."""
        return self.no_reset or ("record" if self.planner == "roadmap" else "off")

    def start_of(self, attempt: int) -> list[float] | None:
        """The explicit start of an attempt (None: the task's sampler draws it)."""
        return None if self.starts is None else self.starts[attempt % len(self.starts)]

    def sha256(self) -> str:
        """Hash of the canonical JSON of the whole spec (without `split`, `starts` or `no_reset` when None, so that a
        job's hash is what it was before splits, as its stored Idempotency-Key record expects)."""
        none = {k for k in ("split", "starts", "no_reset") if getattr(self, k) is None}
        spec = self.model_dump(exclude=none or None)
        return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()
