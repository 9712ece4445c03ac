"""A two-node Ray cluster on loopback (`ray start --head` and a second `ray start` worker node)
runs a generation job whose home is the bucket; a worker node killed mid-job loses nothing."""

import os
import signal
import subprocess
import sys
import time

import boto3
import pytest

from cluster.loopback import alive_nodes, loopback_cluster
from factory.data.store import open_store

JOB = ["--num-demos", "3", "--seed", "5", "--shard-size", "1", "--workers", "2", "--quiet"]


@pytest.fixture
def cluster(s3_server, tmp_path):
    """(RAY_ADDRESS, env, worker-node process): a head and one worker node, 1 CPU each, on
    127.0.0.1 (cluster.loopback)."""
    with loopback_cluster(tmp_path, nodes=2, cpus_per_node=1, env={"FACTORY_STATE_DIR": str(tmp_path / "state")}) as c:
        yield c.address, c.env, c.workers[0]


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
    assert alive_nodes(address, env) == 1  # the node really is gone
    b = open_store("s3://factory-test/cluster-b")
    vb = out.strip().splitlines()[-1]
    assert b.verify(vb) == []
    # The same bytes as the undisturbed run: nothing lost, nothing duplicated.
    assert b.manifest(vb)["files"] == a.manifest(va)["files"]
