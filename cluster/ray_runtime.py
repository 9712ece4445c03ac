"""Connect to Ray: an embedded local instance bound to loopback, or the cluster $RAY_ADDRESS names."""

from __future__ import annotations

import hashlib
import logging
import os
import secrets
import tempfile
import threading
import warnings
from pathlib import Path

# AF_UNIX socket paths are limited to 107 bytes and Ray appends about 62 characters
# (session_<date>_<pid>/sockets/plasma_store) to its temp dir.
MAX_TEMP_DIR = 40


def ray_temp_dir(home: Path) -> Path:
    """The embedded Ray's temp folder: <home>/ray, or a short /tmp path when that one is too long."""
    p = Path(home) / "ray"
    if len(str(p)) <= MAX_TEMP_DIR:
        return p
    digest = hashlib.sha256(str(p).encode()).hexdigest()[:10]
    return Path(tempfile.gettempdir()) / f"cf-ray-{digest}"


def _remove_dead_sessions(temp: Path) -> None:
    """Delete session folders of embedded Rays whose driver is gone (the name ends in its pid)."""
    import shutil

    for d in temp.glob("session_2*"):
        try:
            pid = int(d.name.rsplit("_", 1)[1])
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(d, ignore_errors=True)
        except (ValueError, IndexError, PermissionError):
            continue


def ensure_ray(home: Path, num_cpus: int | None = None) -> dict:
    """Start (or join) Ray once per process; returns a description of what it connected to.

    Call it from the main (or another long-lived) thread: Ray's GCS and raylet are started with
    a parent-death signal and die with the thread that started them.
    """
    # Must be set before Ray is imported: without it the node registers on the machine's
    # external address instead of 127.0.0.1, and the embedded cluster must stay on loopback.
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    import ray

    address = os.environ.get("RAY_ADDRESS") or None
    if not ray.is_initialized():
        if threading.current_thread() is not threading.main_thread():
            warnings.warn("starting Ray outside the main thread: it stops when this thread ends", stacklevel=2)
        if address:
            ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
        else:
            temp = ray_temp_dir(Path(home))
            temp.mkdir(parents=True, exist_ok=True)
            _remove_dead_sessions(temp)  # keeps the temp folder bounded across many runs
            # Keep Ray's auth token in the home folder too, not in ~/.ray.
            token = temp / "auth_token"
            if not token.exists():
                token.write_text(secrets.token_hex(32))
                token.chmod(0o600)
            os.environ.setdefault("RAY_AUTH_TOKEN_PATH", str(token))
            ray.init(
                num_cpus=num_cpus or os.cpu_count(),
                include_dashboard=False,
                _node_ip_address="127.0.0.1",
                _temp_dir=str(temp),
                namespace="contact-factory",
                logging_level=logging.WARNING,
                log_to_driver=False,
                object_store_memory=512 * 1024 * 1024,
            )
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    return {
        "address": address or "embedded",
        "nodes": [n["NodeManagerAddress"] for n in nodes],
        "cpus": int(ray.cluster_resources().get("CPU", 0)),
    }


def shutdown_ray() -> None:
    import ray

    if ray.is_initialized():
        ray.shutdown()
