"""Where a result came from: the code version and the versions of the packages that made it."""

from __future__ import annotations

import subprocess
from importlib import metadata
from pathlib import Path

PACKAGES = ("numpy", "mujoco", "pin", "coal", "proxsuite", "zarr", "ray", "pydantic", "torch", "scipy")


def code_version() -> dict:
    """Git commit of the source tree and whether it had uncommitted changes."""
    src = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=src, capture_output=True, text=True, check=True, timeout=10
        ).stdout.strip()
        dirty = bool(
            subprocess.run(
                ["git", "status", "--porcelain", "--untracked-files=no"],
                cwd=src,
                capture_output=True,
                text=True,
                check=True,
                timeout=10,
            ).stdout.strip()
        )
        return {"git_commit": commit, "dirty": dirty}
    except (OSError, subprocess.SubprocessError):
        return {"git_commit": None, "dirty": None}


def package_versions() -> dict:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


def _plain(obj):
    """Dataclasses, arrays, tuples and numbers as JSON values (floats exact via repr)."""
    import dataclasses

    import numpy as np

    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        # A field marked {"fingerprint": False} (factory.tasks.base.VIEW_ONLY) only changes how a
        # task looks: it is left out, so adding one changes no fingerprint.
        fields = [f for f in dataclasses.fields(obj) if f.metadata.get("fingerprint", True)]
        return {f.name: _plain(getattr(obj, f.name)) for f in fields}
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(x) for x in obj]
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    raise TypeError(f"cannot fingerprint a {type(obj).__name__}")


def fingerprint(obj) -> str:
    """sha256 of a dataclass tree's every field but the view-only ones (a task: its scene, goal,
    bounds and samplers)."""
    import hashlib
    import json

    return hashlib.sha256(json.dumps(_plain(obj), sort_keys=True).encode()).hexdigest()
