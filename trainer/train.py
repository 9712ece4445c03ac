"""Training loop: AdamW, cosine schedule with warm-up, EMA weights, latest and best checkpoints,
exact resume (model, optimiser, schedule, EMA and every random generator are saved)."""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import numpy as np
import torch

from factory.data.format import DatasetStore
from factory.fsio import atomic_open
from trainer.config import TrainConfig
from trainer.data import Normalizer, WindowSampler, compand, delta_range, load_version, split_demos
from trainer.device import autocast
from trainer.errors import BadTrainConfig
from trainer.loader import StepBatches, batches
from trainer.mix import DataMix, MixedSampler, combined_sha256
from trainer.model import DDPM, GoalConditionedUnet
from trainer.policy import CHECKPOINT_FORMAT, Policy, build_model
from trainer.resume import check_resume


class EMA:
    """Exponential moving average of the weights with the warm-up decay of Diffusion Policy."""

    def __init__(self, model: torch.nn.Module, power: float, max_decay: float):
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.max_decay, self.step = power, max_decay, 0

    def decay(self) -> float:
        return min(self.max_decay, max(0.0, 1 - (1 + self.step) ** -self.power))

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        d = self.decay()
        # ema <- d ema + (1 - d) p for every parameter in one call (a Python loop over ~150
        # tensors cost more than the arithmetic at the cpu preset's sizes)
        torch._foreach_lerp_(list(self.model.parameters()), [p.detach() for p in model.parameters()], 1 - d)
        self.step += 1


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW with one fused kernel for all parameters: at the cpu preset's batch of 64, the
    per-tensor update was a tenth of a step (bench/trainer.py)."""
    return torch.optim.AdamW(
        model.parameters(), lr=cfg.lr, betas=(0.95, 0.999), weight_decay=cfg.weight_decay, fused=True
    )


def lr_factor(step: int, warmup: int, total: int, schedule: str = "cosine") -> float:
    """Linear warm-up, then cosine decay to 0 at `total`, or ("constant") the full rate."""
    if step < warmup:
        return (step + 1) / warmup
    if schedule == "constant":
        return 1.0
    return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, total - warmup))))


@dataclass
class Batch:
    obs: torch.Tensor
    actions: torch.Tensor
    goal: torch.Tensor


def make_batch(
    sampler: WindowSampler | MixedSampler,
    norm: Normalizer,
    rng: np.random.Generator,
    size: int,
    index=None,
    device: torch.device | str = "cpu",
    delta_power: float = 1.0,
) -> Batch:
    """Normalised windows; the actions become offsets from the last observed joints, companded
    by `delta_power` (TrainConfig.delta_power)."""
    o, a, g, _ = sampler.sample(rng, size, index)
    delta = a - o[:, -1:, o.shape[2] - a.shape[2] :]

    def t(x):
        return torch.from_numpy(np.ascontiguousarray(x, np.float32)).to(device)

    return Batch(
        t(norm.normalize("state", o)),
        t(compand(norm.normalize("delta", delta), delta_power)),
        t(norm.normalize("goal", g)),
    )


def diffusion_loss(model, ddpm: DDPM, batch: Batch, gen: torch.Generator, bf16: bool | None = None) -> torch.Tensor:
    """Noise-prediction MSE at random diffusion steps (noise drawn on the CPU generator, so a run's
    random stream does not depend on the device); the network under bf16 autocast when `bf16`
    (default: on CUDA)."""
    device = batch.actions.device
    noise = torch.randn(batch.actions.shape, generator=gen).to(device)
    k = torch.randint(0, ddpm.T, (batch.actions.shape[0],), generator=gen).to(device)
    with autocast(device, bf16):
        pred = model(ddpm.add_noise(batch.actions, noise, k), k, batch.obs, batch.goal)
    return torch.nn.functional.mse_loss(pred.float(), noise)


def _cpu(tree):
    """A state dict (or optimiser state) with every tensor on the CPU: checkpoints are device-free."""
    if isinstance(tree, torch.Tensor):
        return tree.detach().cpu()
    if isinstance(tree, dict):
        return {k: _cpu(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return type(tree)(_cpu(v) for v in tree)
    return tree


def source_parts(episodes, manifest) -> tuple[list, tuple[float, ...]] | None:
    """A derived version with stated weights (its lineage's rule): its episodes split by source,
    each drawn with its weight; None for any other version (its windows pooled)."""
    lin = manifest.lineage
    if lin is None or lin.rule.weights is None:
        return None
    source = np.array([d.source for d in manifest.demos])
    parts = [episodes.demo_subset(np.flatnonzero(source == i)) for i in range(len(lin.sources))]
    return parts, tuple(lin.rule.weights)


def _check_same_task(mix: DataMix, manifests: list) -> None:
    """Versions trained together must be of one task, with the same step (one line otherwise)."""
    first = manifests[0]
    for v, m in zip(mix.versions[1:], manifests[1:]):
        if m.task != first.task or m.dt != first.dt:
            raise BadTrainConfig(
                f"--dataset {v} is task {m.task} at dt {m.dt} s, {mix.versions[0]} is {first.task} at "
                f"{first.dt} s: versions trained together must be of one task"
            )


class Trainer:
    """One training run of one dataset version (or a mix of several, trainer/mix.py) into one
    output folder."""

    def __init__(
        self,
        store: DatasetStore,
        version: str | DataMix,
        cfg: TrainConfig,
        out: Path,
        meta: dict,
        device: torch.device | str = "cpu",
        snapshot_steps: tuple[int, ...] = (),
        compile: bool = False,
        rank: int = 0,
        world: int = 1,
        loader_workers: int = 0,
        bf16: bool | None = None,
    ):
        if cfg.batch_size % world:
            raise ValueError(f"batch size {cfg.batch_size} does not split evenly over {world} workers")
        self.cfg, self.out, self.device = cfg, Path(out), torch.device(device)
        # Under DDP (trainer/distributed.py) each of `world` workers draws batch_size / world
        # windows a step from its own generators; gradients are averaged, so a step sees the
        # configured batch. Only rank 0 evaluates and writes checkpoints.
        self.rank, self.world = rank, world
        self.batch = cfg.batch_size // world
        self.snapshot_steps = frozenset(snapshot_steps)
        mix = DataMix.of(version)
        loaded = [load_version(store, v) for v in mix.versions]
        self.manifest, self.manifests = loaded[0][1], [m for _, m, _ in loaded]
        _check_same_task(mix, self.manifests)
        everything = [e for e, _, _ in loaded]
        weights = mix.weights
        by_source = source_parts(everything[0], self.manifest) if mix.single else None
        if by_source is not None:  # a derived version that states its sources' weights
            everything, weights = by_source
        # Offsets are not in the manifest: their range is computed once from the whole data.
        deltas = [delta_range(e, cfg.action_horizon, cfg.run_tolerance) for e in everything]
        delta = (np.min([d[0] for d in deltas], 0), np.max([d[1] for d in deltas], 0))
        self.norm = Normalizer.from_manifests(self.manifests, delta)
        splits = [split_demos(e, cfg.val_fraction, cfg.seed) for e in everything]
        trains = [WindowSampler(t, cfg.obs_horizon, cfg.action_horizon, cfg.run_tolerance) for t, _ in splits]
        vals = [
            WindowSampler(v, cfg.obs_horizon, cfg.action_horizon, cfg.run_tolerance) for _, v in splits if v is not None
        ]
        vals = [v for v in vals if v.num_windows]
        parts = [
            {
                "version": v,
                "manifest_sha256": sha,
                "data_identity_sha256": m.data_identity_sha256,
                "weight": None if mix.weights is None else mix.weights[i],
                "demos": m.num_demos,
            }
            for i, (v, (_, m, sha)) in enumerate(zip(mix.versions, loaded))
        ]
        if len(trains) == 1:
            self.train: WindowSampler | MixedSampler = trains[0]
            self.val: WindowSampler | MixedSampler | None = vals[0] if vals else None
        else:
            empty = [i for i, t in enumerate(trains) if not t.num_windows]
            if empty:
                raise BadTrainConfig(f"part {empty[0]} of the data mix has no training window (too few demos)")
            w = np.asarray(weights if weights is not None else [t.num_windows for t in trains], np.float64)
            self.train = MixedSampler(trains, w / w.sum())
            self.val = MixedSampler(vals, np.full(len(vals), 1.0 / len(vals))) if vals else None
        if mix.single:
            identity = self.manifest.data_identity_sha256
        else:
            identity = combined_sha256([{k: p[k] for k in ("data_identity_sha256", "weight")} for p in parts])
        self.version = mix.name
        self.manifest_sha = mix.manifest_sha256([sha for _, _, sha in loaded])
        episodes = everything[0]
        train_demos = sum(int(len(np.unique(t.demo))) for t, _ in splits)
        torch.manual_seed(cfg.seed)
        features = episodes.features
        self.model = build_model(cfg, episodes.states.shape[1], episodes.actions.shape[1], features).to(self.device)
        self.ema = EMA(self.model, cfg.ema_power, cfg.ema_max_decay)
        # torch.compile fuses the U-Net's small GroupNorm/Mish/FiLM kernels (about 1.4x the training
        # rate on one CPU core, docs/trainer.md, "Speed") for a compile of a few minutes; it shares the
        # parameters, so checkpoints, the EMA and evaluation use the plain module.
        self.train_model = torch.compile(self.model) if compile else self.model
        self.opt = make_optimizer(self.model, cfg)
        self.ddpm = DDPM(cfg.train_steps)
        self.windows = cfg.windows_per_epoch or self.train.num_windows
        self.steps_per_epoch = max(1, self.windows // cfg.batch_size)
        self.total_steps = self.steps_per_epoch * cfg.epochs
        # Windows: batch k is a pure function of (seed, rank, k) (trainer/loader.py), so loader
        # workers can prepare batches ahead. Diffusion noise and steps: one stream per rank.
        self.step_batches = StepBatches(
            self.train, self.norm, self.batch, cfg.seed, rank, self.total_steps, cfg.delta_power
        )
        self.loader_workers = loader_workers
        self.bf16 = self.device.type == "cuda" if bf16 is None else bf16
        if world == 1:
            self.gen = torch.Generator().manual_seed(cfg.seed)
        else:  # one independent stream per rank, a pure function of (seed, rank)
            ss = np.random.SeedSequence([cfg.seed, rank])
            self.gen = torch.Generator().manual_seed(int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1)))
        self.step, self.epoch, self.best = 0, 0, math.inf
        self.meta = {
            **meta,
            "dataset_version": self.version,
            "manifest_sha256": self.manifest_sha,
            "data_identity_sha256": identity,
            "datasets": parts,
            "task": self.manifest.task,
            "planner": "+".join(dict.fromkeys(m.planner for m in self.manifests)),
            "dt": self.manifest.dt,
            "pose_features": features.name,
            # The tilt beyond which the data's executions were rejected: the evaluation's success
            # test holds the policy to the same limit (factory/sim/evaluation.py).
            "max_tilt": float(self.manifest.config.rollout.max_tilt),
            "seed": cfg.seed,
            "device": self.device.type,
            "compiled": compile,
            "bf16": self.bf16,
            "workers": world,
            "train_windows": self.train.num_windows,
            "train_demos": train_demos,
        }

    # --- checkpoints -------------------------------------------------------------------------
    def state(self, rank_rng: list | None = None) -> dict:
        extra = {"rank_rng": rank_rng} if rank_rng is not None else {}
        return {
            **extra,
            "format": CHECKPOINT_FORMAT,
            "config": self.cfg.to_dict(),
            "normalizer": self.norm.to_dict(),
            "meta": self.meta,
            "model": _cpu(self.model.state_dict()),
            "ema": _cpu(self.ema.model.state_dict()),
            "ema_step": self.ema.step,
            "optimizer": _cpu(self.opt.state_dict()),
            "step": self.step,
            "epoch": self.epoch,
            "best": self.best,
            "gen": self.gen.get_state(),
            "torch_rng": torch.get_rng_state(),
        }

    def save(self, name: str, rank_rng: list | None = None) -> Path:
        self.out.mkdir(parents=True, exist_ok=True)
        path = self.out / name
        with atomic_open(path) as f:  # a reader never sees half a checkpoint
            torch.save(self.state(rank_rng), f)
        return path

    def _rank_rng(self) -> list | None:
        """Every rank's generator states, gathered to all (None with one worker): a resumed
        multi-worker run continues each rank's own stream."""
        if self.world == 1:
            return None
        import torch.distributed as dist

        mine = {"gen": self.gen.get_state()}
        out: list = [None] * self.world
        dist.all_gather_object(out, mine)
        return out

    def load(self, path: Path) -> None:
        """Continue the run checkpointed in `path`; refused (CheckpointRefused) when its dataset,
        worker count or training config differ from this Trainer's (trainer/resume.py)."""
        ck = torch.load(path, map_location="cpu", weights_only=True)
        check_resume(ck, str(Path(path).parent), self.cfg, self.version, self.manifest_sha, self.world)
        self.model.load_state_dict(ck["model"])
        self.ema.model.load_state_dict(ck["ema"])
        self.ema.step = ck["ema_step"]
        self.opt.load_state_dict(ck["optimizer"])
        ranks = ck.get("rank_rng")
        self.step, self.epoch, self.best = ck["step"], ck["epoch"], ck["best"]
        own = ranks[self.rank] if ranks else ck
        self.gen.set_state(own["gen"])
        torch.set_rng_state(ck["torch_rng"])

    # --- training ----------------------------------------------------------------------------
    def train_step(self, batch: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None) -> float:
        """One optimiser step on `batch` (default: this step's, StepBatches)."""
        obs, actions, goal = self.step_batches[self.step] if batch is None else batch
        dev, nb = self.device, self.device.type == "cuda"
        b = Batch(obs.to(dev, non_blocking=nb), actions.to(dev, non_blocking=nb), goal.to(dev, non_blocking=nb))
        for group in self.opt.param_groups:
            group["lr"] = self.cfg.lr * lr_factor(
                self.step, self.cfg.warmup_steps, self.total_steps, self.cfg.lr_schedule
            )
        self.model.train()
        loss = diffusion_loss(self.train_model, self.ddpm, b, self.gen, self.bf16)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.ema.update(self.model)
        self.step += 1
        if self.step in self.snapshot_steps and self.rank == 0:  # for the learning curve (bench/learning_curve.py)
            self.save(f"step-{self.step:07d}.pt")
        return loss.item()

    @torch.no_grad()
    def validation_loss(self, n: int = 512) -> float:
        """EMA model's loss on a fixed set of held-out windows (same windows and noise every epoch)."""
        sampler = self.val or self.train
        rng, gen = np.random.default_rng(12345), torch.Generator().manual_seed(12345)
        idx = rng.integers(0, sampler.num_windows, n)
        return float(
            diffusion_loss(
                self.ema.model,
                self.ddpm,
                make_batch(sampler, self.norm, rng, n, idx, self.device, self.cfg.delta_power),
                gen,
            )
        )

    @torch.no_grad()
    def action_error(self, n: int = 256, samples: int = 2) -> float:
        """Mean |sampled - recorded| action (rad) over the executed part of the chunk, of the EMA
        policy on fixed held-out windows (whole demos the training never saw), `samples` draws each."""
        sampler = self.val or self.train
        rng = np.random.default_rng(54321)
        o, a, g, _ = sampler.sample(rng, n, rng.integers(0, sampler.num_windows, n), raw=True)
        policy = Policy(cast(GoalConditionedUnet, self.ema.model), self.norm, self.cfg, self.meta, self.device)
        k = self.cfg.execute
        return float(
            np.mean(
                [
                    np.abs(policy.act(o, g, torch.Generator().manual_seed(s))[:, :k] - a[:, :k]).mean()
                    for s in range(samples)
                ]
            )
        )

    def run(self, progress=None, log=None, on_epoch=None) -> Path:
        """Train to the configured epoch count; returns the best checkpoint's path.

        `on_epoch(record)` runs on every rank after each epoch (rank 0's record, {} elsewhere):
        Ray Train's report, which is also the barrier that keeps ranks in step."""
        stream = batches(self.step_batches, self.step, self.loader_workers, self.device.type == "cuda")
        while self.epoch < self.cfg.epochs:
            t0, losses = time.perf_counter(), []
            for _ in range(self.steps_per_epoch):
                losses.append(self.train_step(next(stream)))
                if progress:
                    progress(self, losses[-1])
            self.epoch += 1
            rank_rng = self._rank_rng()
            if self.rank != 0:
                if on_epoch:
                    on_epoch({})
                continue
            val = self.validation_loss()
            due = self.epoch % self.cfg.action_error_every == 0 or self.epoch == self.cfg.epochs
            act_err = self.action_error() if due else None
            rate = self.steps_per_epoch * self.cfg.batch_size / (time.perf_counter() - t0)
            record = {
                "epoch": self.epoch,
                "step": self.step,
                "loss": float(np.mean(losses)),
                "val_loss": val,
                "val_action_error": act_err,
                "lr": self.opt.param_groups[0]["lr"],
                "samples_per_s": round(rate, 1),
            }
            # the best checkpoint is the one whose sampled actions are closest
            if act_err is not None and act_err < self.best:
                self.best = act_err
                self.save("best.pt", rank_rng)
            self.save("latest.pt", rank_rng)
            if log:
                log.write(json.dumps(record) + "\n")
                log.flush()
            if on_epoch:
                on_epoch(record)
        return self.out / "best.pt"
