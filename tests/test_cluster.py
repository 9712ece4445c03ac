"""A two-node Ray cluster on loopback (`ray start --head` and a second `ray start` worker node)
runs a generation job whose home is the bucket; a worker node killed mid-job loses nothing."""

import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import boto3
import pytest

from factory.data.store import open_store

RAY = str(Path(sys.executable).parent / "ray")
JOB = ["--num-demos", "3", "--seed", "5", "--shard-size", "1", "--workers", "2", "--quiet"]


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _alive_nodes(address: str, env: dict) -> int:
    code = (
        f"import ray; ray.init(address={address!r}, log_to_driver=False, logging_level='ERROR'); "
        "print(sum(n['Alive'] for n in ray.nodes()))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    return int(r.stdout.strip().splitlines()[-1]) if r.returncode == 0 and r.stdout.strip() else 0


def _stop(p: subprocess.Popen) -> None:
    """Stop a `ray start --block` and its node's processes (its process group). A head node takes
    about 30 s to stop on SIGTERM after one of its nodes died (measured): it gets 5 s, then the
    group is killed, which is all a throwaway test cluster needs."""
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


@pytest.fixture
def cluster(s3_server, tmp_path):
    """(RAY_ADDRESS, env, worker-node process): a head and one worker node, 1 CPU each, on
    127.0.0.1. Both are `ray start --block` in their own process group, stopped here (never
    `ray stop`, which would also stop the test session's embedded Ray)."""
    token = tmp_path / "token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    temp = Path(f"/tmp/cf-rc-{secrets.token_hex(3)}")  # Ray's socket paths must stay short
    env = {
        **os.environ,
        "RAY_AUTH_TOKEN_PATH": str(token),
        "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "1",  # a real multi-node cluster, not the embedded mode
        "RAY_USAGE_STATS_ENABLED": "0",
        "RAY_health_check_period_ms": "1000",  # a killed node is declared dead within seconds
        "RAY_health_check_failure_threshold": "3",
        "FACTORY_STATE_DIR": str(tmp_path / "state"),
    }
    port = _free_port()
    address = f"127.0.0.1:{port}"
    node = ["--node-ip-address=127.0.0.1", "--num-cpus=1", "--block", "--disable-usage-stats"]
    out = open(tmp_path / "ray.log", "w")
    head = subprocess.Popen(
        [RAY, "start", "--head", f"--port={port}", "--include-dashboard=false", f"--temp-dir={temp}", *node],
        env=env,
        start_new_session=True,
        stdout=out,
        stderr=subprocess.STDOUT,
    )
    worker = None
    try:
        for _ in range(60):
            if subprocess.run([RAY, "status", f"--address={address}"], capture_output=True, env=env).returncode == 0:
                break
            time.sleep(1)
        worker = subprocess.Popen(
            [RAY, "start", f"--address={address}", *node],
            env=env,
            start_new_session=True,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
        for _ in range(60):
            if _alive_nodes(address, env) == 2:
                break
            time.sleep(1)
        else:
            pytest.fail("the worker node never joined: " + (tmp_path / "ray.log").read_text()[-2000:])
        yield address, {**env, "RAY_ADDRESS": address}, worker
    finally:
        if worker is not None:
            _stop(worker)
        _stop(head)
        out.close()
        subprocess.run(["rm", "-rf", str(temp)])


def _generate(env, home):
    return subprocess.Popen(
        [sys.executable, "-m", "api.cli", "generate", "--home", home, *JOB],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_two_node_cluster_job_into_the_bucket_survives_a_killed_node(cluster, s3_server):
    address, env, worker = cluster
    # 1. Both nodes take shards; every shard goes straight to the bucket's staging.
    p = _generate(env, "s3://factory-test/cluster-a")
    out, err = p.communicate(timeout=900)
    assert p.returncode == 0, err[-3000:]
    a = open_store("s3://factory-test/cluster-a")
    va = out.strip().splitlines()[-1]
    assert a.versions() == [va] and a.verify(va) == [] and a.manifest(va)["num_demos"] == 3
    # 2. The same job again; the worker node is killed (SIGKILL, its whole process group) once
    # its first shard is in the bucket. Ray re-runs the lost shards on the head node.
    p = _generate(env, "s3://factory-test/cluster-b")
    s3 = boto3.client("s3", endpoint_url=s3_server, region_name="us-east-1")
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and p.poll() is None:
        listed = s3.list_objects_v2(Bucket="factory-test", Prefix="cluster-b/staging/").get("Contents", [])
        if any(o["Key"].endswith(".npz") for o in listed):
            break
        time.sleep(0.5)
    os.killpg(worker.pid, signal.SIGKILL)
    out, err = p.communicate(timeout=900)
    assert p.returncode == 0, err[-3000:]
    assert _alive_nodes(address, env) == 1  # the node really is gone
    b = open_store("s3://factory-test/cluster-b")
    vb = out.strip().splitlines()[-1]
    assert b.verify(vb) == []
    # The same bytes as the undisturbed run: nothing lost, nothing duplicated.
    assert b.manifest(vb)["files"] == a.manifest(va)["files"]
