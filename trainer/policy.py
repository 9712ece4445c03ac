"""A trained policy: the EMA denoiser with its normaliser, loaded from a checkpoint."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from trainer.config import TrainConfig
from trainer.data import Normalizer, compand, expand
from trainer.device import autocast
from trainer.errors import BadTrainConfig, CheckpointRefused
from trainer.model import DDPM, GoalConditionedUnet
from trainer.pose_features import PLANAR, PoseFeatures, by_name

# 2: actions are predicted as offsets from the current joints; 3: windows and goals span runs of
# continuing chunks, the split is by demo, the config carries run_tolerance and execute_horizon.
CHECKPOINT_FORMAT = 3
WARM_STRENGTH = 0.5  # a warm start re-noises the previous chunk halfway up the schedule


def build_model(
    cfg: TrainConfig, state_dim: int, action_dim: int, features: PoseFeatures = PLANAR
) -> GoalConditionedUnet:
    """The denoiser for stored states of `state_dim` numbers (the pose as `features` stores it)."""
    net_state = state_dim - features.pose_dim + features.feature_dim
    return GoalConditionedUnet(
        action_dim, net_state, features.goal_dim, cfg.obs_horizon, cfg.model, features.goal_offset
    )


def checkpoint_features(meta: dict) -> PoseFeatures:
    """The pose layout a checkpoint records (format-3 checkpoints written before SE(3) existed
    record none: they are planar)."""
    return by_name(meta.get("pose_features", PLANAR.name))


@dataclass(frozen=True)
class Sampling:
    """How a loaded policy samples, where it differs from its checkpoint (None: the checkpoint's):
    denoising steps, sampler ("ddpm" or "ddim") and starting noise ("chunk" or "fixed"); the
    names are TrainConfig's fields."""

    inference_steps: int | None = None
    sampler: str | None = None
    sampler_noise: str | None = None


@dataclass
class Policy:
    """Observation history and goal in (physical units, poses as the task stores them), an action
    chunk out (physical units)."""

    model: GoalConditionedUnet
    normalizer: Normalizer
    cfg: TrainConfig
    meta: dict  # what the checkpoint records: dataset version, manifest hash, code version, seed, ...
    device: torch.device = torch.device("cpu")

    @property
    def features(self) -> PoseFeatures:
        return checkpoint_features(self.meta)

    @property
    def state_dim(self) -> int:
        """Numbers of an observed state as stored: the object pose (the task's layout) and joints."""
        f = self.features
        return len(self.normalizer.lo["state"]) - f.feature_dim + f.pose_dim

    @property
    def goal_dim(self) -> int:
        """Numbers of a goal: an object pose as the task stores it."""
        return self.features.pose_dim

    @property
    def action_dim(self) -> int:
        return len(self.normalizer.lo["action"])

    def with_sampling(self, sampling: Sampling) -> Policy:
        """This policy sampled as `sampling` says (what it leaves None stays the checkpoint's).
        Fewer steps is a faster, coarser sampler of the same network; a value the config does
        not allow is BadTrainConfig."""
        given = {k: v for k, v in asdict(sampling).items() if v is not None}
        return replace(self, cfg=replace(self.cfg, **given)) if given else self

    def start_noise(self) -> torch.Tensor | None:
        """The one starting draw every chunk shares under `sampler_noise` "fixed" (None: a draw per chunk)."""
        if self.cfg.sampler_noise != "fixed":
            return None
        gen = torch.Generator().manual_seed(self.cfg.seed)
        return torch.randn((1, self.cfg.action_horizon, self.action_dim), generator=gen)

    @torch.no_grad()
    def act(
        self,
        obs: np.ndarray,
        goal: np.ndarray,
        generator: torch.Generator | None = None,
        init: np.ndarray | None = None,
        strength: float = WARM_STRENGTH,
    ) -> np.ndarray:
        """obs (B, h_o, S), goal (B, P) -> actions (B, h_a, A); `init` (B, h_a, A) warm-starts the denoising
        (its offsets are clipped to the trained range [-1, 1] first). Poses are stored poses (P: the
        task's pose size); the goal is absolute."""
        n, dev, f = self.normalizer, self.device, self.features

        def t(x):
            return torch.as_tensor(np.ascontiguousarray(x, np.float32)).to(dev)

        obs = np.asarray(obs, np.float32)
        o = t(n.normalize("state", f.state_features(obs)))
        g = t(n.normalize("goal", f.goal_features(np.asarray(goal, np.float32), obs[:, -1, : f.pose_dim])))
        q = obs[:, -1:, self.state_dim - self.action_dim :]  # actions are offsets from q
        p = self.cfg.delta_power
        x0 = (
            None
            if init is None
            else t(compand(np.clip(n.normalize("delta", np.asarray(init, np.float32) - q), -1.0, 1.0), p))
        )
        shape = (o.shape[0], self.cfg.action_horizon, self.action_dim)
        with autocast(dev):
            x = DDPM(self.cfg.train_steps).sample(
                self.model,
                shape,
                o,
                g,
                self.cfg.inference_steps,
                generator,
                x0,
                strength,
                self.cfg.sampler,
                self.start_noise(),
            )
        return n.unnormalize("delta", expand(x.float().cpu().numpy(), p)) + q


def load_policy(path: str | Path, device: torch.device | str = "cpu") -> Policy:
    """The EMA policy stored in a checkpoint written by the trainer, on `device`."""
    ck = torch.load(path, map_location="cpu", weights_only=True)  # plain data and tensors only: no pickle code
    if ck.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointRefused(
            f"{path}: checkpoint format {ck.get('format')}, this trainer reads format {CHECKPOINT_FORMAT} "
            f"(retrain with this code version)"
        )
    cfg = TrainConfig.from_dict(ck["config"])
    norm = Normalizer.from_dict(ck["normalizer"])
    features = checkpoint_features(ck["meta"])
    state_dim = len(norm.lo["state"]) - features.feature_dim + features.pose_dim
    model = build_model(cfg, state_dim, len(norm.lo["action"]), features)
    model.load_state_dict(ck["ema"])
    device = torch.device(device)
    return Policy(model.to(device).eval(), norm, cfg, ck["meta"], device)


def add_sampling_args(p) -> None:
    """`--inference-steps`, `--sampler`, `--noise`: for the commands that sample a loaded policy
    (trainer eval, policy-server)."""
    p.add_argument(
        "--inference-steps",
        type=int,
        default=None,
        help="strided denoising steps per chunk (default: the checkpoint's; fewer is faster and coarser)",
    )
    p.add_argument(
        "--sampler",
        default=None,
        help="ddpm (fresh noise at every denoising step) or ddim (deterministic given its start; default: the checkpoint's)",
    )
    p.add_argument(
        "--noise",
        default=None,
        help="chunk (a starting draw per chunk) or fixed (one draw for every chunk; default: the checkpoint's)",
    )


def sampling_of(args) -> Sampling:
    """The sampling flags of `add_sampling_args`."""
    return Sampling(args.inference_steps, args.sampler, args.noise)


SAMPLING_FLAGS = {"inference_steps": "--inference-steps", "sampler": "--sampler", "sampler_noise": "--noise"}


def sampling_error(e: BadTrainConfig) -> str:
    """A refused sampling setting as one line naming its flag."""
    field = str(e).split(" ", 1)[0]
    return f"{SAMPLING_FLAGS.get(field, '--inference-steps')}: {e}"


def sampling_or_exit(p, args, policy: Policy) -> Policy:
    """`policy` with the sampling flags applied, or exit 2 with one line naming the flag."""
    try:
        return policy.with_sampling(sampling_of(args))
    except BadTrainConfig as e:
        p.error(sampling_error(e))
        raise  # p.error exits; this keeps the type checker informed
