"""The root of the errors the trainer raises on purpose."""

from __future__ import annotations


class TrainerError(Exception):
    """A training or evaluation problem a user can act on (refused dataset, missing device, ...)."""


class BadTrainConfig(TrainerError, ValueError):
    """Training or run settings outside their constraints (or a dataset too short for them)."""


class CheckpointRefused(TrainerError, ValueError):
    """A checkpoint of another format, or of another dataset than the run resumes."""
