"""What `trainer --resume` must share with the checkpoint it continues, and what it may change.

A resumed run continues its checkpoint's learning-rate schedule, EMA, validation split and random
streams. Anything that shapes those has to be what the checkpoint was trained with: a longer
`epochs` stretches the cosine schedule in mid-run, another `seed` or `val_fraction` draws another
demo split (so validation demos are trained on), another preset is another network. The resume is
refused, naming the first setting that differs; to train differently, start a new run.

One exception: under the "constant" learning-rate schedule the length of a run shapes nothing
before its end (the rate after warm-up is the same at every step), so a run may be resumed with
more `epochs` than it was started with: a finished run is extended, and its checkpoint at step N
is still what an N-step run ends with.
"""

from __future__ import annotations

from pathlib import Path

import torch

from trainer.config import TrainConfig
from trainer.errors import CheckpointRefused
from trainer.policy import CHECKPOINT_FORMAT

# Compared in this order, then every TrainConfig field in its declaration order (a nested one
# as `model.down_dims`, `run_tolerance.position`): preset, model, obs_horizon, action_horizon,
# train_steps, inference_steps, batch_size, epochs, lr, weight_decay, warmup_steps, ema_power,
# ema_max_decay, windows_per_epoch, val_fraction, run_tolerance, execute_horizon, delta_power, seed. Every one
# shapes the network, the data it is trained on, the schedule, the random streams or the choice
# of best.pt (execute_horizon and inference_steps set the held-out action error), so none may
# differ; a config field added later is compared too.
MUST_MATCH = (
    "format",  # the checkpoint layout this trainer reads
    "dataset_version",  # --dataset
    "manifest_sha256",  # the dataset's content (a version name can be republished elsewhere)
    "workers",  # each DDP rank continues its own random stream (trainer/distributed.py)
)
# Settings outside the config that a resume may change: where the files are, and how fast a
# step runs, not what the run computes.
MAY_DIFFER = {
    "--out": "the run folder (it is where latest.pt is found)",
    "--home": "where the dataset is kept (it is identified by its manifest hash)",
    "--threads": "torch CPU threads",
    "--device": "all noise is drawn from CPU generators; on CUDA the U-Net runs under bf16 autocast",
    "--compile": "torch.compile shares the parameters of the plain module",
    "--loader-workers": "batches are a function of the step (trainer/loader.py), whoever prepares them",
    "--precision": "bf16 autocast changes the arithmetic, not what is trained or its random streams",
    "--snapshots": "which extra step checkpoints are kept",
    "code_version": "recorded as the resuming code's in the checkpoints written from then on",
}
# The command-line flag that sets a compared field, for the hint in the refusal.
_FLAGS = {
    "dataset_version": "--dataset",
    "workers": "--workers",
    "preset": "--preset",
    "epochs": "--epochs",
    "seed": "--seed",
    "windows_per_epoch": "--windows-per-epoch",
    "delta_power": "--delta-power",
    "batch_size": "--batch-size",
    "lr": "--lr",
    "lr_schedule": "--lr-schedule",
    "warmup_steps": "--warmup-steps",
    "action_horizon": "--action-horizon",
    "execute_horizon": "--execute-horizon",
    "val_fraction": "--val-fraction",
    "action_error_every": "--action-error-every",
    "model.down_dims": "--down-dims",
}
_ABSENT = object()


def _flat(d: dict, prefix: str = "") -> dict:
    out: dict = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = tuple(v) if isinstance(v, list) else v
    return out


def _show(v) -> str:
    if v is _ABSENT:
        return "absent"
    if isinstance(v, str) and len(v) == 64:  # a sha256: its first 12 digits tell two apart
        return v[:12]
    return str(v)


def resume_refusal(ck: dict, cfg: TrainConfig, version: str, manifest_sha: str, workers: int) -> str | None:
    """Why checkpoint `ck` cannot be resumed with these settings, as "FIELD is A in its
    checkpoint, B here (hint)", or None when every compared setting is the same."""
    ranks = ck.get("rank_rng")
    meta = ck.get("meta", {})
    saved = {
        "format": ck.get("format"),
        "dataset_version": meta.get("dataset_version"),
        "manifest_sha256": meta.get("manifest_sha256"),
        "workers": len(ranks) if ranks else 1,
    }
    here = {
        "format": CHECKPOINT_FORMAT,
        "dataset_version": version,
        "manifest_sha256": manifest_sha,
        "workers": workers,
    }
    if saved["format"] == CHECKPOINT_FORMAT and "rng" in ck:
        return (
            "its batches were drawn from one sequential stream (a trainer before batches became a "
            "function of the step, trainer/loader.py): start a new run"
        )
    if saved["format"] == CHECKPOINT_FORMAT:  # another format's config need not have these fields
        # read as a config, so a field added after the checkpoint was written takes its default
        saved.update(_flat(TrainConfig.from_dict(ck["config"]).to_dict()))
        here.update(_flat(cfg.to_dict()))
        if cfg.lr_schedule == "constant" and saved.get("lr_schedule") == "constant":
            if cfg.epochs < ck["epoch"]:
                return (
                    f"epochs is {cfg.epochs} here, but the checkpoint has trained {ck['epoch']} "
                    f"(an extension needs --epochs of at least {ck['epoch']})"
                )
            saved["epochs"] = here["epochs"]  # the constant schedule does not depend on it
    for key in {**saved, **here}:
        a, b = saved.get(key, _ABSENT), here.get(key, _ABSENT)
        if a != b:
            hint = ""
            if key == "format":
                hint = " (it was written by another trainer version: start a new run)"
            elif key in _FLAGS:
                shown = ",".join(map(str, a)) if isinstance(a, tuple) else a
                hint = (
                    f" (resume it without {_FLAGS[key]})" if a is None else f" (resume it with {_FLAGS[key]} {shown})"
                )
            return f"{key} is {_show(a)} in its checkpoint, {_show(b)} here{hint}"
    return None


def check_resume(ck: dict, where: str, cfg: TrainConfig, version: str, manifest_sha: str, workers: int) -> None:
    """Refuse (CheckpointRefused, one line) to resume run `where` from `ck` with other settings."""
    why = resume_refusal(ck, cfg, version, manifest_sha, workers)
    if why:
        raise CheckpointRefused(f"cannot resume run {where}: {why}")


def read_checkpoint(path: Path) -> dict:
    """A checkpoint's contents, memory-mapped: comparing settings reads no weights."""
    return torch.load(path, map_location="cpu", weights_only=True, mmap=True)
