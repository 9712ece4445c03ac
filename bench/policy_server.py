"""Policy server latency and throughput over loopback: bare inference, REST and WebSocket round
trips at batch 1 (p50, p99), and chunks/s with 8 concurrent WebSocket clients in a bounded loop.

    python bench/policy_server.py [--checkpoint PATH] [--requests 100] [--clients 8] [--duration 60] [--threads 1]

Without --checkpoint it serves an untrained `cpu`-preset model (same size and arithmetic as a
trained one; latency does not depend on the weights). Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import httpx  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from deploy.client import connect  # noqa: E402
from trainer.config import preset  # noqa: E402
from trainer.data import Normalizer  # noqa: E402
from trainer.policy import CHECKPOINT_FORMAT, build_model  # noqa: E402


def synthetic_checkpoint(path: Path) -> Path:
    """An untrained cpu-preset checkpoint shaped for IiwaBimanual."""
    cfg = preset("cpu")
    torch.manual_seed(0)
    model = build_model(cfg, 9, 6)
    lo = np.r_[0.2, -0.6, -1.0, [-2.0] * 6].astype(np.float32)
    norm = Normalizer(
        {"state": lo, "action": lo[3:], "goal": lo[:3], "delta": np.full((60, 6), -1.0, np.float32)},
        {
            "state": -lo + 1.3 * (np.arange(9) < 1),
            "action": -lo[3:],
            "goal": -lo[:3] + np.r_[1.3, 0, 0],
            "delta": np.full((60, 6), 1.0, np.float32),
        },
    )
    torch.save(
        {
            "format": CHECKPOINT_FORMAT,
            "config": cfg.to_dict(),
            "normalizer": norm.to_dict(),
            "meta": {
                "task": "iiwa_bimanual",
                "planner": "none",
                "dt": 0.1,
                "dataset_version": "synthetic",
                "manifest_sha256": "-",
                "seed": 0,
                "code_version": {"git_commit": "bench"},
            },
            "ema": model.state_dict(),
        },
        path,
    )
    return path


def pct(xs, q):
    return float(np.percentile(xs, q))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--requests", type=int, default=100, help="sequential round trips per transport")
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of the concurrent loop")
    ap.add_argument("--threads", type=int, default=1, help="torch threads in the server")
    args = ap.parse_args()

    tmp = tempfile.TemporaryDirectory()
    ck = Path(args.checkpoint) if args.checkpoint else synthetic_checkpoint(Path(tmp.name) / "synthetic.pt")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "--checkpoint",
            str(ck),
            "--port",
            str(port),
            "--threads",
            str(args.threads),
        ],
        env={**os.environ, "OMP_NUM_THREADS": str(args.threads)},
    )
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(240):
            try:
                if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.5)
        else:
            raise RuntimeError(f"policy-server on port {port} did not answer /healthz within 120 s")
        rng = np.random.default_rng(0)
        obs = (np.r_[0.65, 0, 0, [0.0] * 6] + rng.normal(0, 0.1, (3, 9))).astype(np.float32)
        goal = np.array([0.65, 0.0, np.pi], np.float32)

        def loop(transport):
            rt, inf = [], []
            with connect(url, transport=transport) as c:
                for i in range(3):  # warm-up
                    c.act(obs, goal, seed=i)
                for i in range(args.requests):
                    t = time.perf_counter()
                    _, info = c.act(obs, goal, seed=i)
                    rt.append((time.perf_counter() - t) * 1e3)
                    inf.append(info["inference_ms"])
            return rt, inf

        rest_rt, rest_inf = loop("rest")
        ws_rt, ws_inf = loop("ws")
        inference = float(np.median(ws_inf))  # what the server spent in the model for the WebSocket requests

        counts, errors = [0] * args.clients, [0] * args.clients
        lat: list[list[float]] = [[] for _ in range(args.clients)]
        stop = time.perf_counter() + args.duration

        def client(k):
            with connect(url, transport="ws") as c:
                i = 0
                while time.perf_counter() < stop:
                    t = time.perf_counter()
                    try:
                        a, _ = c.act(obs, goal, seed=k * 1_000_000 + i)
                        if a.shape != (60, 6) or not np.all(np.isfinite(a)):
                            errors[k] += 1
                    except Exception:
                        errors[k] += 1
                    lat[k].append((time.perf_counter() - t) * 1e3)
                    counts[k] += 1
                    i += 1

        t0 = time.perf_counter()
        threads = [threading.Thread(target=client, args=(k,)) for k in range(args.clients)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        wall = time.perf_counter() - t0
        all_lat = [x for xs in lat for x in xs]
        out = {
            "checkpoint": str(args.checkpoint or "synthetic cpu preset"),
            "server_threads": args.threads,
            "inference_ms": round(inference, 2),
            "rest_p50_ms": round(pct(rest_rt, 50), 2),
            "rest_p99_ms": round(pct(rest_rt, 99), 2),
            "ws_p50_ms": round(pct(ws_rt, 50), 2),
            "ws_p99_ms": round(pct(ws_rt, 99), 2),
            "ws_overhead_p50_ms": round(pct(ws_rt, 50) - inference, 2),
            "rest_overhead_p50_ms": round(pct(rest_rt, 50) - float(np.median(rest_inf)), 2),
            "concurrent_clients": args.clients,
            "concurrent_chunks_per_s": round(sum(counts) / wall, 2),
            "concurrent_p50_ms": round(pct(all_lat, 50), 1),
            "concurrent_p99_ms": round(pct(all_lat, 99), 1),
            "requests": sum(counts) + 2 * args.requests,
            "errors": int(sum(errors)),
        }
    finally:
        proc.terminate()
        proc.wait(30)
        tmp.cleanup()
    print(f"bare inference (server-side, batch 1): {out['inference_ms']} ms")
    print(f"REST round trip: p50 {out['rest_p50_ms']} ms, p99 {out['rest_p99_ms']} ms")
    print(
        f"WebSocket round trip: p50 {out['ws_p50_ms']} ms, p99 {out['ws_p99_ms']} ms "
        f"({out['ws_overhead_p50_ms']} ms over inference; target <= 10)"
    )
    print(
        f"{args.clients} clients for {args.duration:.0f} s: {out['concurrent_chunks_per_s']} chunks/s, "
        f"p50 {out['concurrent_p50_ms']} ms, {out['errors']} errors"
    )
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
