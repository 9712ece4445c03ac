"""Where the network runs: `--device auto|cpu|cuda`, and what CUDA turns on (TF32 matmuls, bf16 autocast)."""

from __future__ import annotations

import contextlib

import torch

from trainer.errors import TrainerError

DEVICES = ("auto", "cpu", "cuda")


class DeviceUnavailable(TrainerError, ValueError):
    """The requested device does not exist on this machine."""


def resolve_device(name: str) -> torch.device:
    """The torch device for a `--device` value; CUDA also gets TF32 matmuls and convolutions."""
    if name not in DEVICES:
        raise DeviceUnavailable(f"--device must be one of {', '.join(DEVICES)}, got {name!r}")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            build = f"built for CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
            raise DeviceUnavailable(f"--device cuda: no CUDA device is available (torch {torch.__version__}, {build})")
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    return torch.device(name)


def autocast(device: torch.device, bf16: bool | None = None):
    """bf16 autocast (weights, optimiser and checkpoints stay float32) when `bf16`, by default on
    CUDA only: this project's CPUs have no bf16 arithmetic, so there it is for testing the path."""
    if device.type == "cuda" if bf16 is None else bf16:
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def add_device_arg(p) -> None:
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda")


def device_or_exit(p, name: str) -> torch.device:
    """The torch device, or exit 2 with one line (the parser's error) when it is unknown or absent."""
    try:
        return resolve_device(name)
    except DeviceUnavailable as e:
        p.error(str(e))
        raise  # p.error exits; this keeps the type checker informed
