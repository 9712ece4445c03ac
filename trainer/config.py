"""Training configurations: the paper's preset, a CPU-sized one, and a tiny one for tests."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the goal-conditioned 1D U-Net denoiser and its encoders."""

    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 256
    cond_dim: int = 256  # width of the observation/goal tokens and the fused condition
    attn_heads: int = 4


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a training run (recorded in every checkpoint)."""

    preset: str = "paper"
    model: ModelConfig = field(default_factory=ModelConfig)
    obs_horizon: int = 3  # h_o
    action_horizon: int = 60  # h_a (a multiple of 4: the U-Net halves the horizon twice)
    train_steps: int = 100  # diffusion steps in training
    inference_steps: int = 20  # strided steps at inference
    batch_size: int = 256
    epochs: int = 50
    lr: float = 1e-4
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    windows_per_epoch: int | None = None  # default: one window per dataset step
    val_fraction: float = 0.05  # episodes held out for the best-checkpoint choice
    demo_goal_fraction: float = 0.5  # windows whose goal comes from the rest of the demo, not the chunk
    seed: int = 0

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "TrainConfig":
        d = dict(d)
        d["model"] = ModelConfig(**{**d["model"], "down_dims": tuple(d["model"]["down_dims"])})
        return TrainConfig(**d)


PRESETS = {
    "paper": TrainConfig(),
    # What this 2-core CPU machine can train in under an hour: a U-Net 1/8 as wide (1.25 M
    # parameters instead of 65 M) trained for many small steps (18,750 at batch 64) instead of
    # 50 epochs at batch 256. At this budget steps matter more than width: the 4.3 M model
    # (64/128/256) managed 1 step/s and its closed loop failed after 1,000 steps (issue-6 note).
    "cpu": TrainConfig(preset="cpu", model=ModelConfig(down_dims=(32, 64, 128), step_embed_dim=64, cond_dim=64),
                       batch_size=64, epochs=60, lr=3e-4, warmup_steps=500, windows_per_epoch=20_000),
    "tiny": TrainConfig(preset="tiny", model=ModelConfig(down_dims=(16, 32), kernel_size=3, n_groups=4,
                                                         step_embed_dim=16, cond_dim=16, attn_heads=2),
                        batch_size=32, epochs=2, warmup_steps=5, windows_per_epoch=256),
}


def preset(name: str, **overrides) -> TrainConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known presets: {', '.join(PRESETS)}")
    return replace(PRESETS[name], **{k: v for k, v in overrides.items() if v is not None})
