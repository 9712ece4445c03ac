"""The goal-conditioned denoiser: a 1D temporal U-Net with FiLM, conditioned on an observation
history and a goal that MLP encoders embed and cross-attention fuses, plus the DDPM schedule."""

from __future__ import annotations

import math
from typing import Any, cast

import torch
from torch import nn

from trainer.config import SAMPLERS, ModelConfig


class _MishFunction(torch.autograd.Function):
    """Mish, x tanh(softplus(x)), from one exp: tanh(softplus(x)) = n / (n + 2) with
    n = e^x (e^x + 2). torch's own Mish kernel is not vectorised on this machine's CPUs: it took
    a fifth of a training step, this takes half as long (bench/trainer.py). The values agree
    with torch.nn.functional.mish to float rounding (tests/test_trainer.py)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        e = torch.exp(x.clamp(max=20.0))  # past 20, tanh(softplus(x)) is 1 in float32
        t = e.add(2.0).mul_(e)
        t = t.div_(t + 2.0)
        ctx.save_for_backward(x, t)
        return x * t

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        x, t = ctx.saved_tensors
        # d/dx x tanh(sp(x)) = t + x (1 - t^2) sigmoid(x)
        return (1 - t * t).mul_(torch.sigmoid(x)).mul_(x).add_(t).mul_(grad)


class Mish(nn.Module):
    """nn.Mish with the faster kernel above; no parameters, so state dicts are unchanged."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return cast(torch.Tensor, _MishFunction.apply(x))


class StepEmbedding(nn.Module):
    """Sinusoidal embedding of the diffusion step, then an MLP."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, dim * 4), Mish(), nn.Linear(dim * 4, dim))

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freq = torch.exp(-math.log(10000.0) * torch.arange(half, device=k.device) / max(half - 1, 1))
        ang = k.float()[:, None] * freq[None]
        return self.mlp(torch.cat([ang.sin(), ang.cos()], dim=-1))


class ConvBlock(nn.Sequential):
    """Conv1d, GroupNorm, Mish; keeps the length."""

    def __init__(self, c_in: int, c_out: int, k: int, groups: int):
        super().__init__(nn.Conv1d(c_in, c_out, k, padding=k // 2), nn.GroupNorm(groups, c_out), Mish())


class FiLMResBlock(nn.Module):
    """Two conv blocks; the condition sets a per-channel scale and bias after the first."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, k: int, groups: int):
        super().__init__()
        self.b1, self.b2 = ConvBlock(c_in, c_out, k, groups), ConvBlock(c_out, c_out, k, groups)
        self.film = nn.Sequential(Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        return self.b2(self.b1(x) * scale + bias) + self.skip(x)


class ConditionEncoder(nn.Module):
    """Embeds each observed state and the goal with MLPs; the goal token attends to all tokens.

    With `goal_offset` the goal MLP sees the goal and its offset from the current object pose (the
    first goal_dim entries of the last state, normalised alike): the offset is what the pushing
    depends on. Without it the goal is already relative to the current pose (the SE(3) layout,
    trainer/pose_features.py) and is embedded alone."""

    def __init__(self, state_dim: int, goal_dim: int, h_o: int, dim: int, heads: int, goal_offset: bool = True):
        super().__init__()
        self.goal_dim, self.goal_offset = goal_dim, goal_offset
        self.obs = nn.Sequential(nn.Linear(state_dim, dim), Mish(), nn.Linear(dim, dim))
        self.goal = nn.Sequential(nn.Linear((2 if goal_offset else 1) * goal_dim, dim), Mish(), nn.Linear(dim, dim))
        self.pos = nn.Parameter(torch.zeros(1, h_o + 1, dim))  # which history slot (or the goal) a token is
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm = nn.LayerNorm(dim)

    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        x = torch.cat([goal, goal - obs[:, -1, : self.goal_dim]], dim=-1) if self.goal_offset else goal
        g = self.goal(x).unsqueeze(1)
        tokens = torch.cat([self.obs(obs), g], dim=1) + self.pos
        fused, _ = self.attn(tokens[:, -1:], tokens, tokens)
        return self.norm(fused[:, 0] + g[:, 0])


class GoalConditionedUnet(nn.Module):
    """Predicts the noise in an action sequence (B, h_a, A) given step k, observations and goal."""

    def __init__(
        self, action_dim: int, state_dim: int, goal_dim: int, h_o: int, cfg: ModelConfig, goal_offset: bool = True
    ):
        super().__init__()
        self.encoder = ConditionEncoder(state_dim, goal_dim, h_o, cfg.cond_dim, cfg.attn_heads, goal_offset)
        self.step = StepEmbedding(cfg.step_embed_dim)
        cond = cfg.cond_dim + cfg.step_embed_dim
        k, g = cfg.kernel_size, cfg.n_groups
        dims = [action_dim, *cfg.down_dims]
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
            last = i == len(dims) - 2
            self.down.append(
                nn.ModuleList(
                    [
                        FiLMResBlock(a, b, cond, k, g),
                        FiLMResBlock(b, b, cond, k, g),
                        nn.Conv1d(b, b, 3, 2, 1) if not last else nn.Identity(),
                    ]
                )
            )
        mid = dims[-1]
        self.mid = nn.ModuleList([FiLMResBlock(mid, mid, cond, k, g), FiLMResBlock(mid, mid, cond, k, g)])
        self.up = nn.ModuleList()
        for a, b in zip(reversed(dims[2:]), reversed(dims[1:-1])):
            self.up.append(
                nn.ModuleList(
                    [
                        FiLMResBlock(a * 2, b, cond, k, g),
                        FiLMResBlock(b, b, cond, k, g),
                        nn.ConvTranspose1d(b, b, 4, 2, 1),
                    ]
                )
            )
        self.out = nn.Sequential(ConvBlock(dims[1], dims[1], k, g), nn.Conv1d(dims[1], action_dim, 1))

    def forward(self, x: torch.Tensor, k: torch.Tensor, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.denoise(x, k, self.encode(obs, goal))

    def encode(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """The observation-goal condition; the same at every denoising step, so the sampler computes it once."""
        return self.encoder(obs, goal)

    def denoise(self, x: torch.Tensor, k: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        cond = torch.cat([context, self.step(k)], dim=-1)
        h = x.transpose(1, 2)  # (B, A, h_a): convolve along time
        skips = []
        for r1, r2, down in cast(list[tuple[nn.Module, nn.Module, nn.Module]], self.down):
            h = r2(r1(h, cond), cond)
            skips.append(h)
            h = down(h)
        for r in self.mid:
            h = r(h, cond)
        for r1, r2, up in cast(list[tuple[nn.Module, nn.Module, nn.Module]], self.up):
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(r2(r1(h, cond), cond))
        return self.out(h).transpose(1, 2)


class DDPM:
    """Cosine-schedule DDPM: noising for training and a strided ancestral sampler for inference."""

    def __init__(self, train_steps: int = 100):
        self.T = train_steps
        s = 0.008
        t = torch.linspace(0, train_steps, train_steps + 1, dtype=torch.float64) / train_steps
        f = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2
        betas = torch.clamp(1 - f[1:] / f[:-1], max=0.999)
        self.alpha_bar = torch.cumprod(1 - betas, 0).float()  # (T,)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        ab = self.alpha_bar.to(x0.device)[k].view(-1, 1, 1)
        return ab.sqrt() * x0 + (1 - ab).sqrt() * noise

    def timesteps(self, steps: int, start: int | None = None) -> list[int]:
        """`steps` evenly strided steps from `start` (default T-1) down to 0."""
        start = self.T - 1 if start is None else start
        return [int(round(x)) for x in torch.linspace(start, 0, steps).tolist()]

    @torch.no_grad()
    def sample(
        self,
        model: Any,
        shape,
        obs,
        goal,
        steps: int,
        generator: torch.Generator | None = None,
        init: torch.Tensor | None = None,
        strength: float = 0.5,
        kind: str = "ddpm",
        start_noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Denoise from Gaussian noise in `steps` strided steps; with `init` (a warm start), noise
        `init` to the fraction `strength` of the schedule and denoise from there in proportionally
        fewer steps, so the chunk stays in the mode of `init` unless the observation disagrees.

        `kind` "ddpm": the ancestral sampler, fresh noise at every step. "ddim": the deterministic
        DDIM step (eta 0): the chunk is a function of the starting noise and the condition only.
        `start_noise` (broadcast to `shape`) replaces the first draw: with "ddim" and the same
        `start_noise` for every chunk the policy is a deterministic map from observation and goal
        to a chunk, so nearby observations get nearby chunks rather than independent samples."""
        if kind not in SAMPLERS:
            raise ValueError(f"sampler must be one of {', '.join(SAMPLERS)}, got {kind!r}")
        ab = self.alpha_bar.to(obs.device)
        if init is None:
            ks = self.timesteps(steps)
        else:
            ks = self.timesteps(max(2, int(round(steps * strength))), int(round(strength * (self.T - 1))))
        dev = obs.device

        def noise():  # drawn on the (CPU) generator, so CPU and CUDA runs draw the same noise
            return torch.randn(shape, generator=generator).to(dev)

        x = noise() if start_noise is None else start_noise.to(dev).expand(shape).clone()
        if init is not None:
            x = ab[ks[0]].sqrt() * init + (1 - ab[ks[0]]).sqrt() * x
        context = model.encode(obs, goal) if hasattr(model, "encode") else None
        for i, k in enumerate(ks):
            kk = torch.full((shape[0],), k, device=obs.device, dtype=torch.long)
            eps = (model(x, kk, obs, goal) if context is None else model.denoise(x, kk, context)).float()
            a_t = ab[k]
            a_prev = ab[ks[i + 1]] if i + 1 < len(ks) else torch.tensor(1.0, device=obs.device)
            x0 = ((x - (1 - a_t).sqrt() * eps) / a_t.sqrt()).clamp(-1.0, 1.0)
            if i + 1 == len(ks):
                x = x0
                break
            if kind == "ddim":  # x_prev on the deterministic path through x0 and the implied noise
                eps = (x - a_t.sqrt() * x0) / (1 - a_t).sqrt()
                x = a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps
                continue
            # Posterior q(x_prev | x_t, x0) across the stride.
            beta = 1 - a_t / a_prev
            mean = (a_prev.sqrt() * beta / (1 - a_t)) * x0 + ((1 - beta).sqrt() * (1 - a_prev) / (1 - a_t)) * x
            var = beta * (1 - a_prev) / (1 - a_t)
            x = mean + var.clamp(min=1e-20).sqrt() * noise()
        return x
