"""The root of the errors the trainer raises on purpose."""

from __future__ import annotations


class TrainerError(Exception):
    """A training or evaluation problem a user can act on (refused dataset, missing device, ...)."""
