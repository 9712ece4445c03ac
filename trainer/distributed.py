"""`trainer --workers N`: the same training loop on N workers under Ray Train's TorchTrainer
(DistributedDataParallel; gloo on CPU, NCCL on GPU).

Each worker opens the home itself (a bucket home from any node), verifies and loads the version,
and builds the same Trainer with its rank; DDP averages the gradients, so every rank holds the
same weights and EMA. Windows are drawn i.i.d. from per-rank generators (there is no DataLoader
to shard). Rank 0 evaluates, writes latest.pt/best.pt and mirrors them to the home; every rank
calls ray.train.report once per epoch, the barrier that keeps them in step.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from trainer.device import DeviceUnavailable


@dataclass(frozen=True)
class DistributedRun:
    home: str
    version: str
    cfg: dict
    local: str
    remote: str | None
    meta: dict
    threads: int
    resume: bool
    snapshots: tuple[int, ...] = ()
    weights: tuple[float, ...] | None = None  # of the versions in `version` ("v5+v6"), trainer/mix.py


def _train_func(config: dict) -> None:
    import ray.train
    import ray.train.torch
    import torch

    from factory.data.store import open_store
    from trainer.config import TrainConfig
    from trainer.mix import DataMix
    from trainer.runs import RunFolder
    from trainer.train import Trainer

    run = DistributedRun(**config)
    ctx = ray.train.get_context()
    rank, world = ctx.get_world_rank(), ctx.get_world_size()
    torch.set_num_threads(run.threads)
    folder = RunFolder(Path(run.local), run.remote)
    device = ray.train.torch.get_device()
    tr = Trainer(
        open_store(run.home),
        DataMix(DataMix.of(run.version).versions, tuple(run.weights) if run.weights else None),
        TrainConfig.from_dict(run.cfg),
        folder.local,
        run.meta,
        device,
        run.snapshots,
        rank=rank,
        world=world,
    )
    tr.train_model = ray.train.torch.prepare_model(tr.model, move_to_device=False)
    if run.resume:
        latest = folder.fetch("latest.pt")
        if latest is None:
            raise FileNotFoundError(f"--resume: no latest.pt in {folder.where}")
        tr.load(latest)

    def on_epoch(record: dict) -> None:
        if rank == 0:
            folder.sync()
            err = record["val_action_error"]
            print(
                f"trainer: epoch {record['epoch']}/{tr.cfg.epochs}, loss {record['loss']:.4f}, "
                f"val action error {'-' if err is None else f'{err:.4f}'}, {record['samples_per_s']:.0f} samples/s",
                file=sys.stderr,
                flush=True,
            )
        ray.train.report({"epoch": tr.epoch, **record})

    if rank == 0:
        folder.local.mkdir(parents=True, exist_ok=True)
        with open(folder.local / "train_log.jsonl", "a") as log:
            tr.run(log=log, on_epoch=on_epoch)
        folder.sync()
    else:
        tr.run(on_epoch=on_epoch)


def fit(run: DistributedRun, workers: int, device: str, ray_dir: Path) -> None:
    """Run the loop on `workers` Ray Train workers (the embedded Ray, or $RAY_ADDRESS's cluster).

    `device` is --device: cuda asks every worker for a GPU (NCCL), cpu for none (gloo), auto for
    GPUs when the cluster has one per worker."""
    import ray
    from ray.train import RunConfig, ScalingConfig
    from ray.train.torch import TorchTrainer

    from cluster.ray_runtime import ensure_ray

    ensure_ray(ray_dir)
    gpus = ray.cluster_resources().get("GPU", 0)
    use_gpu = device == "cuda" or (device == "auto" and gpus >= workers)
    if device == "cuda" and gpus < workers:
        raise DeviceUnavailable(f"--device cuda --workers {workers}: the Ray cluster has {gpus:g} GPUs")
    trainer = TorchTrainer(
        _train_func,
        train_loop_config=run.__dict__,
        scaling_config=ScalingConfig(num_workers=workers, use_gpu=use_gpu, resources_per_worker={"CPU": 1}),
        run_config=RunConfig(storage_path=str(ray_dir / "ray_train"), name=Path(run.local).name),
    )
    trainer.fit()
