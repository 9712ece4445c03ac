"""`make demo`: start the service in the background (or reuse a running one), submit a small job
through the REST API, follow its events, and print the dashboard URL and the new version.

    python -m api.demo_client [--home factory-data] [--port 8000] [--num-demos 4] [--seed 0]
    python -m api.demo_client --stop
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path


def _get(url: str, timeout: float = 5.0):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return json.loads(r.read())


def _counts(d: dict, target: int) -> str:
    """A job's counters in one phrase (the live ones and the final ones read alike)."""
    extra = f", {d['discarded']} finished past the last demo and discarded" if d.get("discarded") else ""
    return f"{d['accepted']}/{target} accepted of {d['attempted']} attempts ({d['rejected']} rejected{extra})"


def _healthy(url: str) -> bool:
    try:
        return _get(url + "/healthz", 2.0)["status"] == "ok"
    except (OSError, ValueError, KeyError):
        return False


def start_service(home: Path, port: int) -> str:
    url = f"http://127.0.0.1:{port}"
    if _healthy(url):
        print(f"using the service already running at {url}")
        return url
    home.mkdir(parents=True, exist_ok=True)
    log = open(home / "service.log", "ab")
    proc = subprocess.Popen(
        [sys.executable, "-m", "api.cli", "serve", "--port", str(port), "--home", str(home)],
        stdout=log,
        stderr=log,
        start_new_session=True,
    )
    (home / "service.pid").write_text(str(proc.pid))
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if _healthy(url):
            print(f"started the service at {url} (pid {proc.pid}, log {home / 'service.log'})")
            return url
        if proc.poll() is not None:
            sys.exit(f"the service exited with status {proc.returncode}; see {home / 'service.log'}")
        time.sleep(0.3)
    sys.exit("the service did not answer within 120 s")


def stop_service(home: Path) -> None:
    pid_file = home / "service.pid"
    if not pid_file.exists():
        print("no service started by make demo")
        return
    pid = int(pid_file.read_text())
    try:
        os.killpg(pid, signal.SIGTERM)
        print(f"stopped the service (pid {pid})")
    except ProcessLookupError:
        print("the service had already stopped")
    pid_file.unlink()


def main() -> int:
    ap = argparse.ArgumentParser(description="start the service, run a small job through the REST API")
    ap.add_argument("--home", default=os.environ.get("FACTORY_HOME", "factory-data"))
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--num-demos", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--planner", default="greedy")
    ap.add_argument("--stop", action="store_true", help="stop the service a previous run started")
    args = ap.parse_args()
    home = Path(args.home).resolve()
    if args.stop:
        stop_service(home)
        return 0
    url = start_service(home, args.port)
    spec = {
        "task": "iiwa_bimanual",
        "planner": args.planner,
        "num_demos": args.num_demos,
        "seed": args.seed,
        "workers": 2,
        "name": "make-demo",
    }
    req = urllib.request.Request(
        url + "/jobs", data=json.dumps(spec).encode(), method="POST", headers={"content-type": "application/json"}
    )
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            job = json.loads(r.read())
            location = r.headers["Location"]
    except urllib.error.HTTPError as e:
        sys.exit(f"POST /jobs refused: {e.code} {e.read().decode()}")
    print(f"POST /jobs -> 202 {location}: {args.num_demos} {args.planner} demos, seed {args.seed}")
    # Follow the job's server-sent events until it ends.
    with urllib.request.urlopen(url + location + "/events", timeout=600) as stream:
        for raw in stream:
            line = raw.decode().strip()
            if not line.startswith("data: "):
                continue
            ev = json.loads(line[6:])
            d = ev["data"]
            if ev["type"] == "progress":
                print(f"  {_counts(d, args.num_demos)}, {d['demos_per_minute']:.1f} attempts/min", flush=True)
            elif "state" in d:
                print(f"  state {d['state']}", flush=True)
    job = _get(url + location)
    if job["state"] != "succeeded":
        sys.exit(f"job {job['id']} {job['state']}: {job['error']}")
    print(f"  {job['version']}: {_counts(job, args.num_demos)}")
    print(f"dashboard: {url}/   dataset page: {url}/ui/datasets/{job['version']}")
    print("the service keeps running in the background; stop it with `make stop`")
    print(job["version"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
