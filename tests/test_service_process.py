"""`factory serve` as a real process: SIGKILL and restart mid-job, a separately started Ray
cluster through RAY_ADDRESS, and the dashboard opened in headless Chromium."""

import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from factory.data.store import Store

TINY = {"task": "iiwa_bimanual", "planner": "greedy", "num_demos": 1, "seed": 11, "workers": 1, "shard_size": 1}


def free_port() -> int:
    """A free port outside the kernel's ephemeral range (32768-60999) and Ray's worker ports
    (10002-19999): the service binds it only after its embedded Ray has started, and a port
    bind(0) just handed out and released is the next one the kernel gives Ray (seen once)."""
    rng = random.Random()
    for _ in range(100):
        port = rng.randrange(20000, 32000)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port in 20000-32000")


def session_processes(sid: int) -> list[int]:
    """The live (not zombie) processes of session `sid`."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            state, _ppid, _pgrp, session = (d / "stat").read_text().rsplit(")", 1)[1].split()[:4]
        except (OSError, ValueError):
            continue
        if int(session) == sid and state != "Z":
            pids.append(int(d.name))
    return pids


def http(method, url, body=None, timeout=10):
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(url, data=data, method=method, headers={"content-type": "application/json"})
    with urllib.request.urlopen(req, timeout=timeout) as r:
        return r.status, json.loads(r.read() or b"null")


class Service:
    """`factory serve` in its own process group (so a SIGKILL takes its embedded Ray along)."""

    def __init__(self, home: Path, env=None):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "api.cli", "serve", "--port", str(self.port), "--home", str(home)],
            env={**os.environ, **(env or {})},
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            try:
                http("GET", self.url + "/healthz")
                return
            except OSError:
                if self.proc.poll() is not None:
                    raise AssertionError(self.proc.stdout.read().decode() if self.proc.stdout else "") from None
                time.sleep(0.3)
        raise AssertionError("service did not start")

    def wait(self, job_id, states=("succeeded", "failed", "cancelled"), timeout=240):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            job = http("GET", f"{self.url}/jobs/{job_id}")[1]
            if job["state"] in states:
                return job
            time.sleep(0.3)
        raise AssertionError(f"{job_id}: {job}")

    def kill(self):
        """SIGKILL the service and everything its embedded Ray started, and wait until all of it is
        gone. Ray's worker processes have process groups of their own, so killing the service's
        group leaves them running until they notice their raylet died, long enough to finish and
        write a shard; they are still in the service's session."""
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()
        deadline = time.monotonic() + 30
        while (left := session_processes(self.proc.pid)) and time.monotonic() < deadline:
            for pid in left:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            time.sleep(0.1)
        assert not left, f"processes of the killed service still run: {left}"

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.kill()
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)  # Ray helpers left behind, if any
        except ProcessLookupError:
            pass


def test_service_killed_mid_job_resumes_after_restart(tmp_path):
    svc = Service(tmp_path)
    try:
        job = http("POST", svc.url + "/jobs", {**TINY, "num_demos": 3, "seed": 21})[1]
        shards = tmp_path / "staging" / job["id"] / "shards"
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and len(list(shards.glob("shard-*.npz"))) < 1:
            time.sleep(0.2)
        assert list(shards.glob("shard-*.npz")), "no shard finished"
    finally:
        svc.kill()  # SIGKILL: the service and its embedded Ray die mid-job
    assert Store(tmp_path).versions() == []
    finished = {p.name for p in shards.glob("shard-*.npz")}
    svc = Service(tmp_path)
    try:
        done = svc.wait(job["id"])
        assert done["state"] == "succeeded" and done["version"] == "v1", done
        events = urllib.request.urlopen(f"{svc.url}/jobs/{job['id']}/events", timeout=30).read().decode()
        assert "resumed" in events
        assert Store(tmp_path).verify("v1") == [] and Store(tmp_path).manifest("v1")["num_demos"] == 3
        assert len(finished) >= 1
        # The rate counts only what this run made, over this run's time (not the finished
        # shards reused from before the kill against the time since the restart).
        gen = Store(tmp_path).manifest("v1")["generation"]
        assert gen["resumed_attempts"] == len(finished) * TINY["shard_size"]
        made = Store(tmp_path).manifest("v1")["num_demos_attempted"] - gen["resumed_attempts"]
        assert gen["demos_per_minute"] == pytest.approx(60 * made / gen["wall_seconds"], rel=1e-3)
        assert done["demos_per_minute"] == gen["demos_per_minute"]
    finally:
        svc.stop()


def test_job_on_a_separately_started_ray_cluster(tmp_path):
    ray_bin = Path(sys.executable).with_name("ray")
    port = free_port()
    temp = Path("/tmp") / f"cf-rt-{port}"
    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "HOME": str(tmp_path)}
    # Ray >= 2.61 clusters require token auth: the head and every client share ~/.ray/auth_token.
    subprocess.run([str(ray_bin), "get-auth-token", "--generate"], env=env, check=True, capture_output=True, timeout=60)
    # `ray start --block` in its own process group: stopping it must not touch any other Ray on
    # this machine (`ray stop` kills every Ray process of the user, a running service included).
    head = subprocess.Popen(
        [
            str(ray_bin),
            "start",
            "--head",
            "--block",
            f"--port={port}",
            "--node-ip-address=127.0.0.1",
            "--num-cpus=1",
            "--include-dashboard=false",
            f"--temp-dir={temp}",
            "--disable-usage-stats",
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    svc = None
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                time.sleep(0.3)
        # The raylet registers a moment after the GCS port opens; a service that started too
        # early exits, so start it again until it is up (bounded).
        while True:
            try:
                svc = Service(tmp_path / "home", env={**env, "RAY_ADDRESS": f"127.0.0.1:{port}"})
                break
            except AssertionError:
                if time.monotonic() > deadline + 60:
                    raise
                time.sleep(0.5)
        health = http("GET", svc.url + "/healthz")[1]
        assert health["ray"]["address"] == f"127.0.0.1:{port}" and health["ray"]["nodes"] == ["127.0.0.1"]
        job = http("POST", svc.url + "/jobs", TINY)[1]
        assert svc.wait(job["id"])["state"] == "succeeded"
        assert Store(tmp_path / "home").versions() == ["v1"]
    finally:
        if svc:
            svc.stop()
        os.killpg(head.pid, signal.SIGTERM)
        try:
            head.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
        try:
            os.killpg(head.pid, signal.SIGKILL)  # helpers that ignored SIGTERM
        except ProcessLookupError:
            pass
        shutil.rmtree(temp, ignore_errors=True)


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


def dump_dom(url: str, tmp_path, budget_ms: int, *flags: str) -> str:
    """The page's DOM after headless Chromium ran its scripts for `budget_ms` of virtual time."""
    assert CHROMIUM is not None
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", *flags, f"--user-data-dir={tmp_path / 'chrome'}"]
    cmd += [f"--virtual-time-budget={budget_ms}", "--dump-dom", url]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120).stdout


@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (.ci/run installs it)")
def test_dashboard_renders_its_plots_in_headless_chromium(tmp_path):
    svc = Service(tmp_path)
    try:
        job = http("POST", svc.url + "/jobs", TINY)[1]
        assert svc.wait(job["id"])["state"] == "succeeded"
        for path, n_plots in (("/ui/datasets/v1", 5), ("/ui/compare?a=v1&b=v1", 10)):
            dom = dump_dom(svc.url + path, tmp_path, 15000, "--no-first-run", "--window-size=1600,1000")
            # Plotly replaces each empty plot div with an SVG figure once it has drawn.
            assert dom.count('class="main-svg"') >= n_plots, dom[:2000]
            assert dom.count("plot-container") == n_plots
            # The page's layout self-check: no title under Plotly's toolbar, and the plots of a
            # figure fill the page's width (one version: one plot across it).
            assert 'data-title-overlaps="0"' in dom, dom[:600]
            narrowest = float(dom.split('data-narrowest-plot="')[1].split('"')[0])
            assert narrowest > 0.9, narrowest
            # ... and each plot's drawing fills its box: the top views are framed on their data
            # (a whole-bounds heatmap at one scale was a narrow column in a wide page).
            area = float(dom.split('data-narrowest-area="')[1].split('"')[0])
            assert area > 0.4, (path, area)
        dom = dump_dom(svc.url + "/", tmp_path, 8000)
        assert job["id"] in dom and "succeeded" in dom  # the live jobs table filled in by its script
        # The API page renders from the service's own assets (no CDN: an offline lab machine).
        dom = dump_dom(svc.url + "/docs", tmp_path, 10000)
        assert "opblock" in dom and "/datasets/derive" in dom, dom[:1000]
    finally:
        svc.stop()
