"""Policy server I/O: metadata, the JSON action request and response (what `/docs` shows)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class Space(BaseModel):
    """Shape and meaning of one array; a leading batch axis is optional in requests."""

    shape: list[int]
    dtype: str = "float32"
    names: list[str] = []
    unit: str = ""


class AdjustMetadata(BaseModel):
    """The adjustment policy of a served hybrid pair (the main policy's fields are Metadata's)."""

    observation: Space
    obs_horizon: int
    action_horizon: int
    execute_horizon: int
    ensemble: float = 0.0
    warm_start: bool = False
    inference_steps: int
    sampler: str = "ddpm"
    sampler_noise: str = "chunk"
    dataset_version: str
    manifest_sha256: str
    checkpoint_sha256: str
    training_seed: int


class Metadata(BaseModel):
    """What a client needs to drive the policy, and what it was trained from."""

    task: str
    planner: str
    observation: Space  # (h_o, state_dim): the last h_o states, oldest first
    goal: Space  # (P,): an absolute object pose in the task's layout (x, y, yaw; or x, y, z, quaternion)
    # "planar" (x, y, yaw unwrapped) or "se3" (x, y, z, qx, qy, qz, qw; either quaternion sign)
    pose_layout: str = "planar"
    action: Space  # (h_a, action_dim): joint position commands, one per step
    obs_horizon: int
    action_horizon: int
    execute_horizon: int  # actions the policy was trained to run before replanning
    # The closed loop a client runs by default: the temporal-ensembling weight (0: off) and
    # whether each chunk's denoising starts from the previous chunk's rest
    ensemble: float = 0.0
    warm_start: bool = False
    step_seconds: float
    inference_steps: int
    # "ddpm" (fresh noise at every denoising step) or "ddim" (deterministic given its start);
    # sampler_noise "fixed": every chunk starts from one draw, so with ddim the same request
    # always gets the same chunk and its seed changes nothing.
    sampler: str = "ddpm"
    sampler_noise: str = "chunk"
    max_batch: int
    dataset_version: str
    manifest_sha256: str
    # The dataset's data identity (spec fields and every generation setting; schemas/manifest.py).
    data_identity_sha256: str | None = None
    checkpoint_sha256: str
    code_version: dict  # {"git_commit", "dirty"} of the trainer that wrote the checkpoint
    training_seed: int
    preset: str
    device: str = "cpu"  # where the server runs the network
    # Served with --adjust-checkpoint: the hybrid pair's adjustment policy (requests name it with
    # policy="adjust"); None for one policy.
    adjust: AdjustMetadata | None = None


class ActRequest(BaseModel):
    """An observation history and a goal, single (h_o, S) and (P,) or batched (B, h_o, S) and (B, P)."""

    model_config = ConfigDict(extra="forbid")
    obs: list[Any] = Field(description="(h_o, state_dim) or (B, h_o, state_dim) numbers, oldest state first")
    goal: list[Any] = Field(
        description="(P,) or (B, P): the absolute target object pose in the metadata's pose layout "
        "(planar: x [m], y [m], yaw [rad]; se3: x, y, z [m], qx, qy, qz, qw)"
    )
    seed: int | None = Field(None, ge=0, lt=2**53, description="sampler seed; random (and returned) when absent")
    init: list[Any] | None = Field(
        None,
        description="warm start: (h_a, action_dim) or (B, h_a, action_dim) actions "
        "to start the denoising from, e.g. the rest of the last chunk",
    )
    policy: Literal["main", "adjust"] = Field(
        "main", description="which policy of a served hybrid pair answers (adjust: the adjustment policy)"
    )


class ActResponse(BaseModel):
    actions: list[Any] = Field(description="(h_a, action_dim) or (B, h_a, action_dim) joint commands [rad]")
    seed: int
    inference_ms: float
    step_seconds: float


class Health(BaseModel):
    status: str
    checkpoint_sha256: str
