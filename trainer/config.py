"""Training configurations: the paper's preset, a CPU-sized one, and a tiny one for tests."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from trainer.data import RunTolerance
from trainer.errors import BadTrainConfig


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the goal-conditioned 1D U-Net denoiser and its encoders."""

    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 256
    cond_dim: int = 256  # width of the observation/goal tokens and the fused condition
    attn_heads: int = 4

    def __post_init__(self):
        if not self.down_dims or min(self.down_dims) < 1:
            raise BadTrainConfig(f"ModelConfig.down_dims must be positive widths, got {self.down_dims}")
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise BadTrainConfig(f"ModelConfig.kernel_size must be odd and positive, got {self.kernel_size}")
        for name in ("n_groups", "step_embed_dim", "cond_dim", "attn_heads"):
            if getattr(self, name) < 1:
                raise BadTrainConfig(f"ModelConfig.{name} must be at least 1, got {getattr(self, name)}")
        if any(d % self.n_groups for d in self.down_dims):
            raise BadTrainConfig(
                f"ModelConfig.down_dims {self.down_dims} must be multiples of n_groups {self.n_groups}"
            )
        if self.cond_dim % self.attn_heads:
            raise BadTrainConfig(
                f"ModelConfig.cond_dim {self.cond_dim} must be a multiple of attn_heads {self.attn_heads}"
            )


LR_SCHEDULES = ("cosine", "constant")
SAMPLERS = ("ddpm", "ddim")  # trainer/model.py DDPM.sample
SAMPLER_NOISE = ("chunk", "fixed")


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a training run (recorded in every checkpoint; a resume must
    match every field, trainer/resume.py)."""

    preset: str = "paper"
    model: ModelConfig = field(default_factory=ModelConfig)
    obs_horizon: int = 3  # h_o
    action_horizon: int = 60  # h_a (a multiple of 2^(levels-1): the U-Net halves it at each level but the last)
    train_steps: int = 100  # diffusion steps in training
    inference_steps: int = 20  # strided steps at inference
    # The sampler at inference (trainer/model.py DDPM.sample): "ddpm" draws fresh noise at every
    # step; "ddim" is deterministic given its starting noise. `sampler_noise` "chunk" draws that
    # noise for every chunk; "fixed" uses one draw (from `seed`) for every chunk of every episode.
    sampler: str = "ddpm"
    sampler_noise: str = "chunk"
    batch_size: int = 256
    epochs: int = 50
    lr: float = 1e-4
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    # "cosine": warm-up, then cosine decay to 0 at the last step (the schedule depends on the
    # run's length). "constant": warm-up, then lr; with the EMA doing the averaging, a checkpoint
    # at step N is what an N-step run ends with, so a finished run can be extended (trainer/resume.py).
    lr_schedule: str = "cosine"
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    windows_per_epoch: int | None = None  # default: one window per dataset step
    val_fraction: float = 0.05  # demos held out for the best-checkpoint choice
    # Epochs between held-out action errors (the choice of best.pt); the last epoch always has one.
    # A sampled error costs 256 windows x 2 draws x the denoising steps: 6-10 % of a cpu-preset
    # epoch, for a choice the reported figures do not use (they use latest.pt).
    action_error_every: int = 1
    # Chunks that continue one another form one run: windows and goals span it (trainer/data.py).
    # RunTolerance(0, 0, 0) joins only chunks whose reset moved nothing at all.
    run_tolerance: RunTolerance = field(default_factory=RunTolerance)
    execute_horizon: int | None = None  # actions run before replanning in closed loop (None: all h_a)
    # The closed loop's temporal-ensembling weight by default (factory/sim/evaluation.py
    # ensemble_chunk; `trainer eval --ensemble` and the policy client may override it); needs
    # chunks that overlap (execute below h_a). 0: off.
    ensemble: float = 0.0
    warm_start: bool = False  # the closed loop's warm start by default (EvalConfig.warm_start)
    # Companding of the normalised action offsets z in [-1, 1]: the network learns
    # sign(z) |z|^delta_power. Below 1 it widens small offsets: in greedy data the contact
    # windows' offsets fill only 6-8 % of the per-offset range that transits set (docs/trainer.md),
    # so the same network error is a much smaller share of a push. 1.0 is the linear map.
    delta_power: float = 1.0
    seed: int = 0

    def __post_init__(self):
        halvings = len(self.model.down_dims) - 1
        if self.action_horizon < 1 or self.action_horizon % 2**halvings:
            raise BadTrainConfig(
                f"action_horizon must be a positive multiple of {2**halvings} (the U-Net of {halvings + 1} "
                f"levels halves it {halvings} times), got {self.action_horizon}"
            )
        if self.sampler not in SAMPLERS:
            raise BadTrainConfig(f"sampler must be one of {', '.join(SAMPLERS)}, got {self.sampler!r}")
        if self.sampler_noise not in SAMPLER_NOISE:
            raise BadTrainConfig(f"sampler_noise must be one of {', '.join(SAMPLER_NOISE)}, got {self.sampler_noise!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise BadTrainConfig(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}")
        if self.action_error_every < 1:
            raise BadTrainConfig(f"action_error_every must be at least 1, got {self.action_error_every}")
        if self.warmup_steps < 0:
            raise BadTrainConfig(f"warmup_steps must be non-negative, got {self.warmup_steps}")
        if self.obs_horizon < 1:
            raise BadTrainConfig(f"obs_horizon must be at least 1, got {self.obs_horizon}")
        if not 1 <= self.inference_steps <= self.train_steps:
            raise BadTrainConfig(
                f"inference_steps must be in [1, train_steps={self.train_steps}], got {self.inference_steps}"
            )
        if self.execute_horizon is not None and not 1 <= self.execute_horizon <= self.action_horizon:
            raise BadTrainConfig(
                f"execute_horizon must be in [1, action_horizon={self.action_horizon}], got {self.execute_horizon}"
            )
        if not 0 <= self.ensemble < 1:
            raise BadTrainConfig(f"ensemble must be in [0, 1), got {self.ensemble}")
        if self.ensemble and self.execute == self.action_horizon:
            raise BadTrainConfig(
                f"ensemble needs chunks that overlap: execute_horizon ({self.execute}) must be below "
                f"action_horizon ({self.action_horizon})"
            )
        if self.warm_start and self.execute == self.action_horizon:
            raise BadTrainConfig(
                f"warm_start needs an unexecuted rest of the chunk: execute_horizon ({self.execute}) must be "
                f"below action_horizon ({self.action_horizon})"
            )
        for name in ("batch_size", "epochs"):
            if getattr(self, name) < 1:
                raise BadTrainConfig(f"{name} must be at least 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise BadTrainConfig(f"lr must be positive, got {self.lr}")
        if not 0 < self.delta_power <= 1:
            raise BadTrainConfig(f"delta_power must be in (0, 1], got {self.delta_power}")
        if not 0 <= self.val_fraction < 1:
            raise BadTrainConfig(f"val_fraction must be in [0, 1), got {self.val_fraction}")

    @property
    def execute(self) -> int:
        return self.execute_horizon or self.action_horizon

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> TrainConfig:
        d = dict(d)
        d["model"] = ModelConfig(**{**d["model"], "down_dims": tuple(d["model"]["down_dims"])})
        d["run_tolerance"] = RunTolerance(**d["run_tolerance"])
        return TrainConfig(**d)


# The U-Net this 2-core CPU machine trains: 1/8 of the paper's widths, 1.25 M parameters.
CPU_MODEL = ModelConfig(down_dims=(32, 64, 128), step_embed_dim=64, cond_dim=64)

PRESETS = {
    "paper": TrainConfig(),
    # What this 2-core CPU machine can train in under an hour: a U-Net 1/8 as wide (1.25 M
    # parameters instead of 65 M) trained for many small steps (18,750 at batch 64) instead of
    # 50 epochs at batch 256. At this budget steps matter more than width: the 4.3 M model
    # (64/128/256) managed 1 step/s on this machine and its closed loop failed after 1,000 steps.
    # h_a = 32 executed 16 at a time (1.6 s between replans) instead of the paper's 60 in one go:
    # half the cost per sample, so twice the samples in the budget, and a policy that sees the
    # pushed object twice as often (docs/trainer.md, "Reproduction").
    "cpu": TrainConfig(
        preset="cpu",
        model=CPU_MODEL,
        action_horizon=32,
        execute_horizon=16,
        batch_size=64,
        epochs=60,
        lr=3e-4,
        warmup_steps=500,
        windows_per_epoch=25_600,
    ),
    # The most closed-loop success per CPU-minute found on this 2-core machine (docs/trainer.md,
    # "The recipe"): `cpu`'s network, h_a 16 executed 8 at a time, batch 256 at lr 1e-3: 1.9x the
    # samples per second of `cpu`, 66 % against 41 % at the same 14-16 minutes on the tuning
    # seed. The constant schedule was as good as cosine there (71 % against 66 %) and lets a run
    # be extended. Each new chunk is blended with the previous one's rest (ensemble 0.5) and
    # denoised from it (warm start): 76 % and 5.5 yaw sign changes per episode against 66 % and
    # 9.2. The action error is computed only at the end (it cost 6-10 % of every epoch).
    "cpu-hour": TrainConfig(
        preset="cpu-hour",
        model=CPU_MODEL,
        action_horizon=16,
        execute_horizon=8,
        ensemble=0.5,
        warm_start=True,
        batch_size=256,
        epochs=180,
        lr=1e-3,
        lr_schedule="constant",
        warmup_steps=1000,
        windows_per_epoch=51_200,
        action_error_every=1_000_000,
    ),
    "tiny": TrainConfig(
        preset="tiny",
        model=ModelConfig(down_dims=(16, 32), kernel_size=3, n_groups=4, step_embed_dim=16, cond_dim=16, attn_heads=2),
        batch_size=32,
        epochs=2,
        warmup_steps=5,
        windows_per_epoch=256,
    ),
}


def with_task_horizons(cfg: TrainConfig, planar: bool, obs_horizon: int, action_horizon: int) -> TrainConfig:
    """The horizons a run on a task's data trains with. The presets' horizons were chosen for the
    planar IiwaBimanual pushes (h_a 32 executed 16 at a time on `cpu`) and stay theirs; a task
    whose object moves in SE(3) brings its own (the AllegroHand tasks: the paper's h_o 10 and
    h_a 40 at 0.05 s, the whole chunk executed: 2 s between replans)."""
    if planar:
        return cfg
    return replace(
        cfg,
        obs_horizon=obs_horizon,
        action_horizon=action_horizon,
        execute_horizon=None,
        ensemble=0.0,
        warm_start=False,
    )


def preset(name: str, **overrides) -> TrainConfig:
    if name not in PRESETS:
        raise BadTrainConfig(f"unknown preset {name!r}; known presets: {', '.join(PRESETS)}")
    return replace(PRESETS[name], **{k: v for k, v in overrides.items() if v is not None})
