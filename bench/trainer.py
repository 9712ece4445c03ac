"""Trainer speed: training samples/s at batch 256, sampler windows/s, and the latency of one
20-step action chunk at batch 1 and batch 100, against a reference 1D U-Net of the same widths.

    python bench/trainer.py [--preset cpu|paper|tiny] [--threads N] [--steps 5] [--rounds 3] [--compile]

The reference is written here from the Diffusion Policy paper's description of its CNN denoiser:
residual blocks of Conv1d-GroupNorm-Mish with FiLM from one global condition (the diffusion-step
embedding concatenated with the flattened observations and goal), two blocks and a stride-2
convolution per level, transposed convolutions up. It has no encoder: the condition is the raw
vector. `ratio_vs_reference` is our training rate over its training rate, timed in the same
process, alternating, at batch 256 (`preset_batch_ratio_vs_reference`: at the preset's batch). A
training step includes the optimiser and the EMA: ours as trainer/train.py runs them (fused
AdamW, one-call EMA), the reference's as a plain implementation would (torch's default AdamW, a
per-tensor EMA loop). With `--compile` ours is also timed under torch.compile (`trainer
--compile`) and `compiled_ratio_vs_reference` compares that with the eager reference.

Uses synthetic episodes shaped like IiwaBimanual data (100 demos' worth of steps, 9-dim state,
6-dim action) so it needs no dataset. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402

from trainer.config import preset  # noqa: E402
from trainer.data import Episodes, Normalizer, WindowSampler, delta_range  # noqa: E402
from trainer.model import DDPM  # noqa: E402
from trainer.policy import Policy, build_model  # noqa: E402
from trainer.train import EMA, diffusion_loss, make_batch, make_optimizer  # noqa: E402


def synthetic(n_steps: int = 200_000, n_episodes: int = 2000, seed: int = 0) -> Episodes:
    rng = np.random.default_rng(seed)
    ends = np.sort(rng.choice(np.arange(50, n_steps), n_episodes - 1, replace=False))
    ends = np.append(ends, n_steps).astype(np.int64)
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    states = np.cumsum(rng.normal(0, 0.01, (n_steps, 9)), axis=0).astype(np.float32)
    return Episodes(states, states[:, 3:] + 0.01, starts, ends)


class RefBlock(nn.Module):
    """Conv1d-GroupNorm-Mish twice, FiLM (scale, bias) from the global condition after the first."""

    def __init__(self, c_in, c_out, cond, k, g):
        super().__init__()
        self.c1 = nn.Sequential(nn.Conv1d(c_in, c_out, k, padding=k // 2), nn.GroupNorm(g, c_out), nn.Mish())
        self.c2 = nn.Sequential(nn.Conv1d(c_out, c_out, k, padding=k // 2), nn.GroupNorm(g, c_out), nn.Mish())
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond, 2 * c_out))
        self.res = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x, c):
        scale, bias = self.film(c).unsqueeze(-1).chunk(2, 1)
        return self.c2(self.c1(x) * scale + bias) + self.res(x)


class ReferenceUnet(nn.Module):
    """The Diffusion Policy paper's 1D conditional U-Net, as its text describes it."""

    def __init__(self, action_dim, global_dim, dims, step_dim, k, g):
        super().__init__()
        self.step_dim = step_dim
        self.step = nn.Sequential(nn.Linear(step_dim, 4 * step_dim), nn.Mish(), nn.Linear(4 * step_dim, step_dim))
        cond = step_dim + global_dim
        io = [action_dim, *dims]
        self.down = nn.ModuleList(
            [
                nn.ModuleList(
                    [
                        RefBlock(a, b, cond, k, g),
                        RefBlock(b, b, cond, k, g),
                        nn.Conv1d(b, b, 3, 2, 1) if i < len(dims) - 1 else nn.Identity(),
                    ]
                )
                for i, (a, b) in enumerate(zip(io[:-1], io[1:]))
            ]
        )
        self.mid = nn.ModuleList([RefBlock(dims[-1], dims[-1], cond, k, g) for _ in range(2)])
        self.up = nn.ModuleList(
            [
                nn.ModuleList(
                    [RefBlock(2 * b, a, cond, k, g), RefBlock(a, a, cond, k, g), nn.ConvTranspose1d(a, a, 4, 2, 1)]
                )
                for a, b in zip(reversed(dims[:-1]), reversed(dims[1:]))
            ]
        )
        self.out = nn.Sequential(
            nn.Conv1d(dims[0], dims[0], k, padding=k // 2),
            nn.GroupNorm(g, dims[0]),
            nn.Mish(),
            nn.Conv1d(dims[0], action_dim, 1),
        )

    def forward(self, x, k, obs, goal):
        half = self.step_dim // 2
        f = torch.exp(-torch.log(torch.tensor(10000.0)) * torch.arange(half) / (half - 1))
        e = k.float()[:, None] * f[None]
        c = torch.cat([self.step(torch.cat([e.sin(), e.cos()], -1)), obs.flatten(1), goal], -1)
        h, skips = x.transpose(1, 2), []
        for b1, b2, down in self.down:
            h = b2(b1(h, c), c)
            skips.append(h)
            h = down(h)
        for b in self.mid:
            h = b(h, c)
        for b1, b2, up in self.up:
            h = up(b2(b1(torch.cat([h, skips.pop()], 1), c), c))
        return self.out(h).transpose(1, 2)


def reference_ema_update(ema: nn.Module, model: nn.Module, decay: float) -> None:
    """The EMA step as Diffusion Policy's EMAModel writes it: one update per parameter tensor."""
    with torch.no_grad():
        for e, p in zip(ema.parameters(), model.parameters()):
            e.mul_(decay).add_(p.detach(), alpha=1 - decay)


def train_rate(model, sampler, norm, ddpm, batch: int, steps: int, rounds: int = 3, ours: bool = True) -> float:
    """Median samples/s over `rounds` timings of `steps` training steps (one warm-up step first).
    A step is what the trainer runs: batch, loss, backward, AdamW, EMA. `ours`: the trainer's
    optimiser and EMA (trainer/train.py); otherwise the reference's (torch's default AdamW and a
    per-tensor EMA loop)."""
    cfg = preset("cpu")
    if ours:
        opt = make_optimizer(model, cfg)
        ema = EMA(model, cfg.ema_power, cfg.ema_max_decay)
    else:
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        ref_ema = copy.deepcopy(model).requires_grad_(False)
    rng, gen = np.random.default_rng(0), torch.Generator().manual_seed(0)

    def step():
        loss = diffusion_loss(model, ddpm, make_batch(sampler, norm, rng, batch), gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if ours:
            ema.update(model)
        else:
            reference_ema_update(ref_ema, model, 0.999)

    step()
    rates = []
    for _ in range(rounds):
        t = time.perf_counter()
        for _ in range(steps):
            step()
        rates.append(steps * batch / (time.perf_counter() - t))
    return float(np.median(rates))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--steps", type=int, default=5, help="timed training steps at batch 256")
    ap.add_argument("--rounds", type=int, default=3, help="alternating timings of ours and the reference (median)")
    ap.add_argument("--compile", action="store_true", help="also time our U-Net under torch.compile")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = preset(args.preset)
    ep = synthetic()
    lo, hi = ep.states.min(0), ep.states.max(0)
    dlo, dhi = delta_range(ep, cfg.action_horizon)
    norm = Normalizer(
        {"state": lo, "action": lo[3:], "goal": lo[:3], "delta": dlo},
        {"state": hi, "action": hi[3:], "goal": hi[:3], "delta": dhi},
    )
    sampler = WindowSampler(ep, cfg.obs_horizon, cfg.action_horizon)
    rng = np.random.default_rng(0)

    t = time.perf_counter()
    n = 0
    while time.perf_counter() - t < 2.0:
        make_batch(sampler, norm, rng, 256)  # what one training step consumes, as tensors
        n += 256
    windows_per_s = n / (time.perf_counter() - t)

    model = build_model(cfg, 9, 6)
    params = sum(p.numel() for p in model.parameters())
    mc = cfg.model
    ref = ReferenceUnet(6, cfg.obs_horizon * 9 + 3, list(mc.down_dims), mc.step_embed_dim, mc.kernel_size, mc.n_groups)
    ref_params = sum(p.numel() for p in ref.parameters())
    ddpm = DDPM(cfg.train_steps)
    b = 256
    # Ours and the reference alternate, so a change in the machine's load hits both alike.
    ours_r, ref_r, ours_p, ref_p = [], [], [], []
    for _ in range(args.rounds):
        ours_r.append(train_rate(model, sampler, norm, ddpm, b, args.steps, 1))
        ref_r.append(train_rate(ref, sampler, norm, ddpm, b, args.steps, 1, ours=False))
        if cfg.batch_size != b:
            k = args.steps * b // cfg.batch_size
            ours_p.append(train_rate(model, sampler, norm, ddpm, cfg.batch_size, k, 1))
            ref_p.append(train_rate(ref, sampler, norm, ddpm, cfg.batch_size, k, 1, ours=False))
    train_per_s, ref_per_s = float(np.median(ours_r)), float(np.median(ref_r))
    preset_rates = (float(np.median(ours_p)), float(np.median(ref_p))) if ours_p else (train_per_s, ref_per_s)
    compiled_per_s = (
        train_rate(torch.compile(build_model(cfg, 9, 6)), sampler, norm, ddpm, b, args.steps) if args.compile else None
    )

    model.eval()
    policy = Policy(model, norm, cfg, {})
    lat = {}
    for batch in (1, 100):
        o, _, g, _ = sampler.sample(rng, batch, raw=True)
        policy.act(o, g)  # warm-up
        times = []
        for _ in range(5 if batch == 1 else 2):
            t = time.perf_counter()
            policy.act(o, g, torch.Generator().manual_seed(0))
            times.append((time.perf_counter() - t) * 1e3)
        lat[batch] = float(np.median(times))
    ref.eval()
    with torch.no_grad():
        o, _, g, _ = sampler.sample(rng, 1, raw=True)
        ot, gt = (
            torch.from_numpy(norm.normalize("state", o)).float(),
            torch.from_numpy(norm.normalize("goal", g)).float(),
        )
        times = []
        for _ in range(6):
            t = time.perf_counter()
            ddpm.sample(ref, (1, cfg.action_horizon, 6), ot, gt, cfg.inference_steps, torch.Generator().manual_seed(0))
            times.append((time.perf_counter() - t) * 1e3)
        ref_lat = float(np.median(times[1:]))
    out = {
        "preset": cfg.preset,
        "params": params,
        "reference_params": ref_params,
        "threads": torch.get_num_threads(),
        "train_samples_per_s": round(train_per_s, 1),
        "reference_train_samples_per_s": round(ref_per_s, 1),
        "ratio_vs_reference": round(train_per_s / ref_per_s, 3),
        "preset_batch": cfg.batch_size,
        "preset_batch_train_samples_per_s": round(preset_rates[0], 1),
        "preset_batch_reference_samples_per_s": round(preset_rates[1], 1),
        "preset_batch_ratio_vs_reference": round(preset_rates[0] / preset_rates[1], 3),
        **(
            {
                "compiled_train_samples_per_s": round(compiled_per_s, 1),
                "compiled_ratio_vs_reference": round(compiled_per_s / ref_per_s, 3),
            }
            if compiled_per_s
            else {}
        ),
        "reference_chunk_ms_batch1": round(ref_lat, 2),
        "sampler_windows_per_s": round(windows_per_s, 1),
        "sampler_over_train": round(windows_per_s / train_per_s, 1),
        "chunk_ms_batch1": round(lat[1], 2),
        "chunk_ms_batch100": round(lat[100], 2),
    }
    print(f"preset {cfg.preset}: {params / 1e6:.2f} M parameters, {out['threads']} threads")
    print(
        f"  reference U-Net: {ref_params / 1e6:.2f} M parameters, {ref_per_s:.0f} samples/s, "
        f"{ref_lat:.1f} ms per batch-1 chunk; ours/reference {out['ratio_vs_reference']}x"
    )
    print(
        f"  at the preset's batch {cfg.batch_size}: {preset_rates[0]:.0f} against {preset_rates[1]:.0f} samples/s, "
        f"{out['preset_batch_ratio_vs_reference']}x"
    )
    print(
        f"  training: {train_per_s:.0f} samples/s at batch 256; sampler: {windows_per_s:.0f} windows/s "
        f"({out['sampler_over_train']}x)"
    )
    print(f"  one {cfg.inference_steps}-step chunk: {lat[1]:.1f} ms at batch 1, {lat[100]:.1f} ms at batch 100")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
