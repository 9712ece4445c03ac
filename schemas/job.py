"""The job spec: what a user asks the factory to generate (CLI flags and `POST /jobs` bodies)."""

from __future__ import annotations

import hashlib
import json
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

MAX_DEMOS = 100_000
MAX_WORKERS = 256

TaskName = Literal["iiwa_bimanual"]
PlannerName = Literal["greedy", "rrt"]
ExecutionMode = Literal["open-loop", "closed-loop"]  # factory.rollout.EXECUTION_MODES


class JobSpec(BaseModel):
    """A dataset generation job; every field is recorded in the published manifest."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    task: TaskName = "iiwa_bimanual"
    planner: PlannerName = "greedy"
    execution: ExecutionMode = Field(default="closed-loop", description="how plans are executed in MuJoCo "
                                     "(part of the data's identity)")
    num_demos: int = Field(ge=1, le=MAX_DEMOS, description="accepted demos to publish")
    # JSON numbers are exact only up to 2^53: above it a client's float rounding can push a valid seed
    # past the bound (the fuzz test found 2^63 - 1 arriving as 2^63).
    seed: int = Field(default=0, ge=0, le=2**53 - 1)
    workers: int = Field(default=2, ge=1, le=MAX_WORKERS, description="shards run at once")
    shard_size: int = Field(default=2, ge=1, le=1000, description="demo attempts per shard (part of the data's identity)")
    max_attempts_factor: float = Field(default=3.0, ge=1.0, le=100.0,
                                       description="give up after num_demos x this many attempts")
    name: str | None = Field(default=None, max_length=64, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    notes: str | None = Field(default=None, max_length=2000)

    @property
    def max_attempts(self) -> int:
        return max(self.num_demos, int(round(self.num_demos * self.max_attempts_factor)))

    def data_identity(self) -> dict:
        """The fields that determine the published bytes (not how many workers made them)."""
        return {k: v for k, v in self.model_dump().items() if k in ("task", "planner", "execution", "num_demos", "seed", "shard_size")}

    def sha256(self) -> str:
        """Hash of the canonical JSON of the whole spec."""
        return hashlib.sha256(json.dumps(self.model_dump(), sort_keys=True).encode()).hexdigest()
