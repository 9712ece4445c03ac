"""A real multi-node Ray cluster on one machine: `ray start --head` and `ray start` worker nodes,
all bound to 127.0.0.1, each `--block` in its own process group (what the cluster tests and the
scaling benchmark run jobs on; a deployment starts its nodes with the recipes in deploy/)."""

from __future__ import annotations

import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

RAY = str(Path(sys.executable).parent / "ray")


@dataclass(frozen=True)
class LoopbackCluster:
    address: str  # RAY_ADDRESS of the head
    env: dict  # the environment a driver joins it with (RAY_ADDRESS and the auth token set)
    head: subprocess.Popen
    workers: list[subprocess.Popen]  # one per worker node: killing its group kills the node


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def alive_nodes(address: str, env: dict) -> int:
    """Nodes the cluster's GCS reports alive (0 when it cannot be reached)."""
    code = (
        f"import ray; ray.init(address={address!r}, log_to_driver=False, logging_level='ERROR'); "
        "print(sum(n['Alive'] for n in ray.nodes()))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    return int(r.stdout.strip().splitlines()[-1]) if r.returncode == 0 and r.stdout.strip() else 0


def stop_node(p: subprocess.Popen) -> None:
    """Stop a `ray start --block` and its node's processes (its process group). A head node takes
    about 30 s to stop on SIGTERM after one of its nodes died (measured): it gets 5 s, then the
    group is killed, which is all a throwaway cluster needs."""
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(p.pid, signal.SIGKILL)  # what is left of the group: raylet, GCS, workers
    except ProcessLookupError:
        pass
    p.wait()


@contextmanager
def loopback_cluster(
    workdir: Path, nodes: int = 2, cpus_per_node: int = 1, env: dict | None = None
) -> Iterator[LoopbackCluster]:
    """A head and `nodes - 1` worker nodes with `cpus_per_node` CPUs each, on 127.0.0.1, with a
    fresh auth token in `workdir`; stopped on exit (never `ray stop`, which would also stop an
    embedded Ray of the same user). Raises RuntimeError when a node does not join in 60 s."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    token = workdir / "ray-token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    temp = Path(f"/tmp/cf-rc-{secrets.token_hex(3)}")  # Ray's socket paths must stay short
    base = {
        **os.environ,
        **(env or {}),
        "RAY_AUTH_TOKEN_PATH": str(token),
        "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "1",  # a real multi-node cluster, not the embedded mode
        "RAY_USAGE_STATS_ENABLED": "0",
        "RAY_health_check_period_ms": "1000",  # a killed node is declared dead within seconds
        "RAY_health_check_failure_threshold": "3",
    }
    address = f"127.0.0.1:{_free_port()}"
    node = ["--node-ip-address=127.0.0.1", f"--num-cpus={cpus_per_node}", "--block", "--disable-usage-stats"]
    log = open(workdir / "ray.log", "w")
    port = address.rsplit(":", 1)[1]
    head = subprocess.Popen(
        [RAY, "start", "--head", f"--port={port}", "--include-dashboard=false", f"--temp-dir={temp}", *node],
        env=base,
        start_new_session=True,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    workers: list[subprocess.Popen] = []
    try:
        for _ in range(60):
            if subprocess.run([RAY, "status", f"--address={address}"], capture_output=True, env=base).returncode == 0:
                break
            time.sleep(1)
        for _ in range(nodes - 1):
            workers.append(
                subprocess.Popen(
                    [RAY, "start", f"--address={address}", *node],
                    env=base,
                    start_new_session=True,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )
            )
        for _ in range(60):
            if alive_nodes(address, base) == nodes:
                break
            time.sleep(1)
        else:
            raise RuntimeError("a worker node never joined: " + (workdir / "ray.log").read_text()[-2000:])
        yield LoopbackCluster(address, {**base, "RAY_ADDRESS": address}, head, workers)
    finally:
        for w in workers:
            stop_node(w)
        stop_node(head)
        log.close()
        subprocess.run(["rm", "-rf", str(temp)])
