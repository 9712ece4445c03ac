"""Closed-loop evaluation of a local checkpoint (or a hybrid pair): its sampler driven by
`factory.sim.evaluation.rollout`."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from factory.sim.evaluation import Actor, EvalConfig, EvalResult, HybridConfig, rollout
from trainer.policy import Policy


def _act(policy: Policy):
    def act(obs, goal, s, init):
        return policy.act(obs, goal, torch.Generator().manual_seed(s), init)

    return act


def evaluate(
    policy: Policy,
    episodes: int,
    seed: int,
    cfg: EvalConfig = EvalConfig(),
    starts: np.ndarray | None = None,
    task: str | None = None,
    adjust: Policy | None = None,
    hybrid: HybridConfig | None = None,
) -> EvalResult:
    """Closed-loop episodes of a local policy (all running episodes batched in one network call)
    on its own task, or on `task` (another task of the same scene and pose layout: AllegroHand-Hard
    goals for a policy trained on Easy data). With `adjust`, the hybrid policy: `policy` until the
    switch, then `adjust` (HybridConfig)."""

    overlap = (cfg.execute or policy.cfg.execute) < policy.cfg.action_horizon
    if cfg.ensemble is None:  # the policy's own blend and warm start, where its chunks overlap
        cfg = replace(cfg, ensemble=policy.cfg.ensemble if overlap else 0.0)
    if cfg.warm_start is None:
        cfg = replace(cfg, warm_start=policy.cfg.warm_start and overlap)
    if cfg.max_tilt is None and "max_tilt" in policy.meta:
        # The tilt limit the checkpoint's dataset was generated with (older checkpoints do not
        # record it: the evaluation then uses the generator's default).
        cfg = replace(cfg, max_tilt=float(policy.meta["max_tilt"]))
    second = None
    if adjust is not None:
        second = Actor(_act(adjust), adjust.cfg.obs_horizon, adjust.cfg.action_horizon, adjust.cfg.execute)
    return rollout(
        _act(policy),
        task or policy.meta["task"],
        float(policy.meta["dt"]),
        policy.cfg.obs_horizon,
        policy.cfg.action_horizon,
        episodes,
        seed,
        cfg,
        starts,
        policy.cfg.execute,
        adjust=second,
        hybrid=hybrid,
    )
