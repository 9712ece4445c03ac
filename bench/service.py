"""Load on the job service over loopback: dashboard and API reads while a job runs, then a burst
of job submissions.

    python bench/service.py [--reads 200] [--submissions 100] [--concurrency 10]

Starts `factory serve` on a free loopback port with a fresh home, publishes a small dataset,
starts a longer job, then (1) `--reads` GETs of dashboard pages and API routes, (2)
`--submissions` POST /jobs (each cancelled right after, so they never take the CPU from the
running job), both from `--concurrency` threads. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

READ_PATHS = ("/", "/ui/datasets/v1", "/ui/compare?a=v1&b=v1", "/jobs", "/datasets", "/datasets/v1", "/healthz")


def request(method: str, url: str, body: dict | None = None) -> tuple[int, float, bytes]:
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(url, data=data, method=method, headers={"content-type": "application/json"})
    t = time.perf_counter()
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            payload = r.read()
            return r.status, time.perf_counter() - t, payload
    except urllib.error.HTTPError as e:
        return e.code, time.perf_counter() - t, e.read()
    except OSError:
        return 0, time.perf_counter() - t, b""


def wait_job(url: str, job_id: str, states: tuple[str, ...], timeout: float = 600) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = json.loads(request("GET", f"{url}/jobs/{job_id}")[2])
        if job["state"] in states:
            return job
        time.sleep(0.5)
    raise RuntimeError(f"{job_id} did not reach {states}")


def latency_stats(lat: list[float]) -> dict:
    ms = np.array(lat) * 1e3
    return {
        "p50_ms": round(float(np.percentile(ms, 50)), 2),
        "p95_ms": round(float(np.percentile(ms, 95)), 2),
        "max_ms": round(float(ms.max()), 2),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reads", type=int, default=200)
    ap.add_argument("--submissions", type=int, default=100)
    ap.add_argument("--concurrency", type=int, default=10)
    args = ap.parse_args()

    home = Path(tempfile.mkdtemp(prefix="cf-svc-"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "api.cli", "serve", "--port", str(port), "--home", str(home)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    out: dict = {}
    try:
        deadline = time.monotonic() + 120
        while request("GET", url + "/healthz")[0] != 200:
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("service did not start")
            time.sleep(0.3)
        spec = {"task": "iiwa_bimanual", "planner": "greedy", "num_demos": 2, "seed": 0, "workers": 2}
        first = json.loads(request("POST", url + "/jobs", spec)[2])
        wait_job(url, first["id"], ("succeeded",))
        running = json.loads(request("POST", url + "/jobs", {**spec, "num_demos": 40, "seed": 1})[2])
        wait_job(url, running["id"], ("running",))
        print(f"service at {url}; v1 published; job {running['id']} running", flush=True)

        paths = [READ_PATHS[i % len(READ_PATHS)] for i in range(args.reads)]
        with ThreadPoolExecutor(args.concurrency) as pool:
            t = time.perf_counter()
            reads = list(pool.map(lambda p: request("GET", url + p), paths))
            wall = time.perf_counter() - t
        errors = sum(code != 200 for code, _, _ in reads)
        state = json.loads(request("GET", f"{url}/jobs/{running['id']}")[2])["state"]
        out["reads"] = {
            "n": args.reads,
            "errors": errors,
            "job_state_during": state,
            "per_s": round(args.reads / wall, 1),
            **latency_stats([lt for _, lt, _ in reads]),
        }
        per_path = {p: latency_stats([lt for (c, lt, _), q in zip(reads, paths) if q == p]) for p in READ_PATHS}
        print(
            f"{args.reads} reads at concurrency {args.concurrency} while a job runs: {errors} errors, "
            f"p50 {out['reads']['p50_ms']} ms, p95 {out['reads']['p95_ms']} ms, max {out['reads']['max_ms']} ms"
        )
        for p, st in per_path.items():
            print(f"  {p:26} p50 {st['p50_ms']:8.2f} ms  p95 {st['p95_ms']:8.2f} ms")

        def submit(i: int):
            code, lt, body = request("POST", url + "/jobs", {**spec, "num_demos": 1, "seed": 1000 + i})
            if code == 202:
                request("POST", f"{url}/jobs/{json.loads(body)['id']}/cancel")
            return code, lt

        with ThreadPoolExecutor(args.concurrency) as pool:
            subs = list(pool.map(submit, range(args.submissions)))
        errors = sum(code != 202 for code, _ in subs)
        out["submissions"] = {"n": args.submissions, "errors": errors, **latency_stats([lt for _, lt in subs])}
        print(
            f"{args.submissions} submissions at concurrency {args.concurrency}: {errors} errors, "
            f"p50 {out['submissions']['p50_ms']} ms, p95 {out['submissions']['p95_ms']} ms"
        )
        request("POST", f"{url}/jobs/{running['id']}/cancel")
    finally:
        proc.send_signal(signal.SIGTERM)  # the service stops its own Ray on the way out
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            pass
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # anything of its process group left behind
        except ProcessLookupError:
            pass
    out["reads_p95_ms"] = out.get("reads", {}).get("p95_ms")
    out["errors"] = out.get("reads", {}).get("errors", 0) + out.get("submissions", {}).get("errors", 0)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
