"""Trainer speed: training samples/s at batch 256, sampler windows/s, and the latency of one
20-step action chunk at batch 1 and batch 100.

    python bench/trainer.py [--preset cpu|paper|tiny] [--threads N] [--steps 5]

Uses synthetic episodes shaped like IiwaBimanual data (100 demos' worth of steps, 9-dim state,
6-dim action) so it needs no dataset. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from trainer.config import preset  # noqa: E402
from trainer.data import Episodes, Normalizer, WindowSampler, delta_range  # noqa: E402
from trainer.model import DDPM  # noqa: E402
from trainer.policy import Policy, build_model  # noqa: E402
from trainer.train import diffusion_loss, make_batch  # noqa: E402


def synthetic(n_steps: int = 200_000, n_episodes: int = 2000, seed: int = 0) -> Episodes:
    rng = np.random.default_rng(seed)
    ends = np.sort(rng.choice(np.arange(50, n_steps), n_episodes - 1, replace=False))
    ends = np.append(ends, n_steps).astype(np.int64)
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    states = np.cumsum(rng.normal(0, 0.01, (n_steps, 9)), axis=0).astype(np.float32)
    return Episodes(states, states[:, 3:] + 0.01, starts, ends)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--steps", type=int, default=5, help="timed training steps")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = preset(args.preset)
    ep = synthetic()
    lo, hi = ep.states.min(0), ep.states.max(0)
    dlo, dhi = delta_range(ep, cfg.action_horizon)
    norm = Normalizer({"state": lo, "action": lo[3:], "goal": lo[:3], "delta": dlo},
                      {"state": hi, "action": hi[3:], "goal": hi[:3], "delta": dhi})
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
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    ddpm = DDPM(cfg.train_steps)
    b = 256

    gen = torch.Generator().manual_seed(0)

    def step():
        loss = diffusion_loss(model, ddpm, make_batch(sampler, norm, rng, b), gen)
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()  # warm-up
    t = time.perf_counter()
    for _ in range(args.steps):
        step()
    train_per_s = args.steps * b / (time.perf_counter() - t)

    model.eval()
    policy = Policy(model, norm, cfg, {})
    lat = {}
    for batch in (1, 100):
        o, _, g, _ = sampler.sample(rng, batch)
        policy.act(o, g)  # warm-up
        times = []
        for _ in range(5 if batch == 1 else 2):
            t = time.perf_counter()
            policy.act(o, g, torch.Generator().manual_seed(0))
            times.append((time.perf_counter() - t) * 1e3)
        lat[batch] = float(np.median(times))
    out = {"preset": cfg.preset, "params": params, "threads": torch.get_num_threads(),
           "train_samples_per_s": round(train_per_s, 1), "sampler_windows_per_s": round(windows_per_s, 1),
           "sampler_over_train": round(windows_per_s / train_per_s, 1),
           "chunk_ms_batch1": round(lat[1], 2), "chunk_ms_batch100": round(lat[100], 2)}
    print(f"preset {cfg.preset}: {params / 1e6:.2f} M parameters, {out['threads']} threads")
    print(f"  training: {train_per_s:.0f} samples/s at batch 256; sampler: {windows_per_s:.0f} windows/s "
          f"({out['sampler_over_train']}x)")
    print(f"  one {cfg.inference_steps}-step chunk: {lat[1]:.1f} ms at batch 1, {lat[100]:.1f} ms at batch 100")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
