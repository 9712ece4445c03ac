"""Checks on what a client sends, shared by the REST and WebSocket routes: every problem is an
InputError naming its field, raised before the model runs."""

from __future__ import annotations

from dataclasses import dataclass
from numbers import Real

import numpy as np

from deploy.errors import DeployError

MAX_BATCH = 256


class InputError(DeployError, ValueError):
    """One bad field of a request."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field, self.message = field, message


@dataclass(frozen=True)
class Spaces:
    h_o: int
    state_dim: int
    h_a: int
    action_dim: int
    goal_dim: int = 3


@dataclass(frozen=True)
class ActInput:
    obs: np.ndarray  # (B, h_o, S) float32
    goal: np.ndarray  # (B, G) float32: an absolute object pose in the task's layout
    init: np.ndarray | None  # (B, h_a, A) float32
    seed: int | None
    batched: bool
    policy: str = "main"  # which policy of a served pair answers ("main" or "adjust")


POLICIES = ("main", "adjust")


def _leaves_are_numbers(x) -> bool:
    if isinstance(x, (list, tuple)):
        return all(_leaves_are_numbers(v) for v in x)
    return isinstance(x, Real) and not isinstance(x, bool)


def as_array(field: str, value, tail: tuple[int, ...]) -> tuple[np.ndarray, bool]:
    """`value` (nested lists or an ndarray) as float32 of shape tail or (B, *tail); returns (array (B, *tail), batched)."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind != "f":
            raise InputError(field, f"dtype must be float32 or float64, got {value.dtype}")
        a = value
    else:
        if not isinstance(value, (list, tuple)) or not _leaves_are_numbers(value):
            raise InputError(field, "must be an array of numbers")
        try:
            a = np.asarray(value, dtype=np.float64)
        except ValueError:
            raise InputError(field, "ragged nested lists: every row must have the same length") from None
    if a.shape == tail:
        a, batched = a[None], False
    elif a.ndim == len(tail) + 1 and a.shape[1:] == tail:
        batched = True
    else:
        want = f"{list(tail)} or [B, {', '.join(map(str, tail))}]"
        raise InputError(field, f"shape must be {want}, got {list(a.shape)}")
    if not 1 <= a.shape[0] <= MAX_BATCH:
        raise InputError(field, f"batch size must be in [1, {MAX_BATCH}], got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise InputError(field, "contains NaN or Inf")
    a = a.astype(np.float32)
    if not np.all(np.isfinite(a)):
        raise InputError(field, "values overflow float32")
    return a, batched


def check_request(req: dict, spaces: Spaces | dict[str, Spaces]) -> ActInput:
    """Validate a decoded request {obs, goal, [seed], [init], [policy]} against the spaces of the
    policy it names (a served pair: "main" or "adjust"); raises InputError."""
    if not isinstance(req, dict):
        raise InputError("body", "must be a map with fields obs and goal")
    unknown = sorted(set(map(str, req)) - {"obs", "goal", "seed", "init", "policy"})
    if unknown:
        raise InputError(unknown[0], "unknown field (known: obs, goal, seed, init, policy)")
    served = spaces if isinstance(spaces, dict) else {"main": spaces}
    policy = req.get("policy") or "main"
    if policy not in POLICIES:
        raise InputError("policy", f"must be one of {', '.join(POLICIES)}, got {policy!r}")
    if policy not in served:
        raise InputError("policy", "this server serves one policy (start it with --adjust-checkpoint for a pair)")
    spaces = served[policy]
    for f in ("obs", "goal"):
        if f not in req or req[f] is None:
            raise InputError(f, "field required")
    obs, batched = as_array("obs", req["obs"], (spaces.h_o, spaces.state_dim))
    goal, g_batched = as_array("goal", req["goal"], (spaces.goal_dim,))
    if g_batched != batched or len(goal) != len(obs):
        raise InputError(
            "goal",
            f"batch of {len(goal) if g_batched else 'none'} does not match obs ({len(obs) if batched else 'none'})",
        )
    init = None
    if req.get("init") is not None:
        init, i_batched = as_array("init", req["init"], (spaces.h_a, spaces.action_dim))
        if i_batched != batched or len(init) != len(obs):
            raise InputError("init", "batch does not match obs")
    seed = req.get("seed")
    if seed is not None and (
        isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**53
    ):
        raise InputError("seed", "must be an integer in [0, 2^53)")  # exact in JSON
    return ActInput(obs, goal, init, None if seed is None else int(seed), batched, policy)
