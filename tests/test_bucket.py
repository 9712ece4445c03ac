"""Bucket homes (s3://bucket/prefix) against a real S3 server on loopback: the publish protocol
under concurrent and killed writers, verify, garbage collection and the errors a user sees."""

import json
import os
import subprocess
import sys
import threading
import time

import boto3
import numpy as np
import pytest
import zarr
from obstore.store import S3Store
from test_store import WRITER, tiny_version  # the same publisher and version, on a bucket home
from test_trainer import trainer_cli

from factory.data.bucket import BucketError, BucketStore
from factory.data.format import StoreError
from factory.data.store import open_store


def s3(endpoint):
    return boto3.client("s3", endpoint_url=endpoint, region_name="us-east-1")


def keys(endpoint, prefix):
    out = s3(endpoint).list_objects_v2(Bucket="factory-test", Prefix=prefix).get("Contents", [])
    return sorted(o["Key"] for o in out)


def test_publish_verify_and_read_back_with_plain_zarr(s3_server, bucket_home):
    store = open_store(bucket_home)
    assert isinstance(store, BucketStore) and store.versions() == []
    assert tiny_version(store) == "v1" and tiny_version(store, "second") == "v2"
    assert store.versions() == ["v1", "v2"] and store.latest() == "v2"
    assert store.verify("v1") == [] and store.manifest("v2")["note"] == "second"
    assert store.document("v1", "views.json") == {"note": "job"}
    # A reader with only boto3 and zarr: ref -> prefix -> the Zarr group.
    prefix = bucket_home.removeprefix("s3://factory-test/")
    ref = json.loads(s3(s3_server).get_object(Bucket="factory-test", Key=f"{prefix}/refs/v1.json")["Body"].read())
    g = zarr.open_group(zarr.storage.ObjectStore(S3Store("factory-test", prefix=f"{prefix}/{ref['prefix']}")), mode="r")
    np.testing.assert_array_equal(g["data/object_pose"][:], np.random.default_rng(0).random((20, 3)).astype(np.float32))
    assert g.attrs["version"] == "v1"
    # No staging is left behind, and nothing the refs do not name.
    assert keys(s3_server, f"{prefix}/staging/") == []
    assert store.gc(grace_s=0) == []


def test_concurrent_publishers_get_distinct_versions(s3_server, bucket_home):
    store = open_store(bucket_home)
    out: list[str] = []
    threads = [
        threading.Thread(target=lambda i=i: out.append(tiny_version(open_store(bucket_home), f"j{i}")))
        for i in range(4)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(out, key=lambda v: int(v[1:])) == ["v1", "v2", "v3", "v4"]
    assert store.versions() == ["v1", "v2", "v3", "v4"]
    assert all(store.verify(v) == [] for v in out)
    assert sorted(store.manifest(v)["note"] for v in out) == ["j0", "j1", "j2", "j3"]
    assert store.latest() == "v4"


@pytest.mark.parametrize("point", ["publish:before_manifest", "publish:after_manifest", "publish:after_ref"])
def test_killed_publisher_leaves_no_version_or_a_complete_one(s3_server, bucket_home, point):
    store = open_store(bucket_home)
    tiny_version(store, "first")
    env = {**os.environ, "FACTORY_FAILPOINT": point, "FACTORY_LEASE_SECONDS": "1"}
    r = subprocess.run([sys.executable, "-c", WRITER, bucket_home, "killed"], env=env, capture_output=True, text=True)
    assert r.returncode == -9, r.stderr
    time.sleep(1.2)  # the dead writer's lease lapses
    if point == "publish:after_ref":
        assert store.versions() == ["v1", "v2"] and store.verify("v2") == []
    else:
        assert store.versions() == ["v1"]
    assert store.verify("v1") == []
    # The dead writer's objects: kept during the grace period, then collected (never v1's).
    assert store.gc() == []
    removed = store.gc(grace_s=0)
    assert "staging/killed" in removed
    assert any(p.startswith("objects/killed-") for p in removed) == (point != "publish:after_ref")
    n = len(store.versions())
    assert store.verify("v1") == [] and tiny_version(store, "next") == f"v{n + 1}"


def test_a_repeated_ref_create_is_read_back_not_taken_for_a_conflict(s3_server, bucket_home):
    # A client that retries a create whose reply was lost gets 412 for its own ref: reading the
    # ref back shows it is ours, so the version is v1, not v2 (and no v2 is made).
    env = {**os.environ, "FACTORY_FAILPOINT": "publish:repeat_ref"}
    r = subprocess.run([sys.executable, "-c", WRITER, bucket_home, "j"], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "v1" and open_store(bucket_home).versions() == ["v1"]


def test_verify_catches_a_flipped_byte_and_a_stray_object(s3_server, bucket_home):
    store = open_store(bucket_home)
    v = tiny_version(store)
    prefix = f"{bucket_home.removeprefix('s3://factory-test/')}/{store.ref(v)['prefix']}"
    chunk = f"{prefix}/data/object_pose/c/0/0"
    client = s3(s3_server)
    body = bytearray(client.get_object(Bucket="factory-test", Key=chunk)["Body"].read())
    body[len(body) // 2] ^= 0x01
    client.put_object(Bucket="factory-test", Key=chunk, Body=bytes(body))
    client.put_object(Bucket="factory-test", Key=f"{prefix}/stray", Body=b"x")
    assert open_store(bucket_home).verify(v) == [
        "data/object_pose/c/0/0: sha256 mismatch",
        "stray: not in the manifest",
    ]
    # A rewritten manifest no longer matches the sha256 in its ref.
    man = f"{prefix}/manifest.json"
    doc = json.loads(client.get_object(Bucket="factory-test", Key=man)["Body"].read())
    client.put_object(Bucket="factory-test", Key=man, Body=json.dumps({**doc, "files": {}}).encode())
    with pytest.raises(StoreError, match="does not match the sha256 its ref names"):
        open_store(bucket_home).manifest(v)


def test_unreachable_endpoint_and_bad_names_give_one_line(s3_server, bucket_home, monkeypatch):
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")
    with pytest.raises(BucketError) as e:
        open_store(bucket_home).versions()
    msg = str(e.value)
    assert "\n" not in msg and "cannot reach s3://factory-test/" in msg and "127.0.0.1:9" in msg
    monkeypatch.setenv("AWS_ENDPOINT_URL", s3_server)
    # moto answers a missing bucket with 404 NoSuchBucket, and now and then (seen once in a fresh
    # clone's CI run) with 403 AccessDenied: either way one line naming the home.
    with pytest.raises(BucketError, match="s3://no-such-bucket/x .*(does not exist|refused the credentials)"):
        open_store("s3://no-such-bucket/x").versions()
    with pytest.raises(BucketError, match="valid S3 bucket name"):
        open_store("s3://A_B/x")


def test_cli_on_a_bucket_home(s3_server, bucket_home):
    store = open_store(bucket_home)
    v = tiny_version(store)

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "api.cli", *args], capture_output=True, text=True)

    r = cli("datasets", "verify", v, "--home", bucket_home)
    assert r.returncode == 0 and "OK" in r.stdout, r.stdout + r.stderr
    r = cli("datasets", "gc", "--home", bucket_home, "--grace-hours", "0")
    assert r.returncode == 0, r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "api.cli", "datasets", "list", "--home", bucket_home],
        capture_output=True,
        text=True,
        env={**os.environ, "AWS_ENDPOINT_URL": "http://127.0.0.1:9"},
    )
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "cannot reach" in r.stderr, r.stderr


@pytest.fixture(scope="module")
def bucket_dataset(ray_info, s3_server):
    """A 2-demo dataset generated on the session's Ray straight into a bucket home."""
    from schemas.job import JobSpec
    from workers.job import run_job

    home = "s3://factory-test/generated"
    res = run_job(JobSpec(num_demos=2, seed=3, shard_size=1, workers=2), home)
    return home, res.version


def test_train_from_a_bucket_with_checkpoints_in_the_bucket(bucket_dataset, s3_server, tmp_path, monkeypatch):
    import torch

    from trainer.runs import local_checkpoint

    home, version = bucket_dataset
    monkeypatch.setenv("FACTORY_STATE_DIR", str(tmp_path / "state"))
    assert open_store(home).verify(version) == []
    r = trainer_cli(
        "--dataset",
        version,
        "--home",
        home,
        "--preset",
        "tiny",
        "--epochs",
        "1",
    )
    assert r.returncode == 0, r.stderr[-2000:]
    best = r.stdout.strip().splitlines()[-1]
    assert best == f"{home}/runs/{version}-tiny-seed0/best.pt"
    run_keys = keys(s3_server, f"generated/runs/{version}-tiny-seed0/")
    assert {k.rsplit("/", 1)[1] for k in run_keys} >= {"best.pt", "latest.pt", "train_log.jsonl"}
    # The checkpoint comes back from its URL (what `policy-server --checkpoint s3://...` does).
    ck = torch.load(local_checkpoint(best), weights_only=True)
    assert ck["meta"]["manifest_sha256"] == open_store(home).manifest_sha256(version)
    # A second run into the same bucket prefix is refused without --resume.
    r = trainer_cli("--dataset", version, "--home", home, "--preset", "tiny")
    assert r.returncode == 2 and "already holds a run" in r.stderr


def test_trainer_refuses_a_flipped_byte_in_the_bucket(bucket_dataset, s3_server, tmp_path):
    home, version = bucket_dataset
    src = open_store(home)
    # A copy of the version under another home, one byte of one chunk flipped.
    client = s3(s3_server)
    prefix = src.ref(version)["prefix"]
    for k in keys(s3_server, f"generated/{prefix}/") + [f"generated/refs/{version}.json"]:
        body = client.get_object(Bucket="factory-test", Key=k)["Body"].read()
        if k.endswith("data/action/c/0/0"):
            body = body[:-1] + bytes([body[-1] ^ 0xFF])
        client.put_object(Bucket="factory-test", Key="flipped/" + k.removeprefix("generated/"), Body=body)
    bad = "s3://factory-test/flipped"
    assert open_store(bad).verify(version) == ["data/action/c/0/0: sha256 mismatch"]
    r = trainer_cli(
        "--dataset",
        version,
        "--home",
        bad,
        "--preset",
        "tiny",
        "--out",
        str(tmp_path),
    )
    assert r.returncode == 2 and "failed verification" in r.stderr and "sha256 mismatch" in r.stderr


def test_the_service_and_dashboard_read_a_bucket_home(bucket_dataset, ray_info, tmp_path, monkeypatch):
    from fastapi.testclient import TestClient

    from api.app import create_app

    home, version = bucket_dataset
    monkeypatch.setenv("FACTORY_STATE_DIR", str(tmp_path / "state"))
    with TestClient(create_app(home, max_running=0)) as client:
        assert client.get("/healthz").json()["home"] == home
        assert [d["version"] for d in client.get("/datasets").json()["datasets"]] == [version]
        assert client.get(f"/datasets/{version}").json()["num_demos"] == 2
        assert client.get(f"/datasets/{version}/views").status_code == 200
        demo = client.get(f"/datasets/{version}/demos/1").json()
        assert len(demo["executed"]["object_pose"]) > 0
        page = client.get(f"/ui/datasets/{version}")
        assert page.status_code == 200 and version in page.text
    assert (tmp_path / "state" / "jobs.sqlite3").exists()  # the job database is this machine's
    # A service whose bucket cannot be reached refuses to start, in one line.
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")
    r = subprocess.run([sys.executable, "-m", "api.cli", "serve", "--home", home], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "cannot reach" in r.stderr, r.stderr


def test_an_unreachable_endpoint_is_not_read_as_refused_credentials():
    """The store's messages, as obstore words them (recorded from moto and from a closed port): a
    403 status is refused credentials; a duration that holds the digits 403 is not."""
    from factory.data.bucket import refused_credentials

    unreachable = (
        "Generic S3 error: Error performing list request: Error performing GET http://127.0.0.1:9/"
        "factory-test?list-type=2&prefix=x%2F in 1.403612ms, after 3 retries, max_retries: 3, "
        "retry_timeout: 60s  - HTTP error: error sending request"
    )
    refused = (
        "Generic S3 error: Error performing list request: Error performing GET http://127.0.0.1:46131/"
        "factory-test?list-type=2&prefix=x%2F in 35.458479ms - Server returned non-2xx status code: "
        '403 Forbidden: <?xml version="1.0" encoding="utf-8"?>'
    )
    assert not refused_credentials(unreachable)
    assert refused_credentials(refused)
    assert refused_credentials("<Code>InvalidAccessKeyId</Code>")


def test_refused_credentials_give_one_line(s3_server, bucket_home):
    import httpx

    # moto's server checks signatures against its IAM users once auth is switched on (after 0
    # more unauthenticated requests); the test's key belongs to no user.
    httpx.post(f"{s3_server}/moto-api/reset-auth", content=b"0").raise_for_status()
    try:
        r = subprocess.run(
            [sys.executable, "-m", "api.cli", "datasets", "list", "--home", bucket_home],
            capture_output=True,
            text=True,
        )
    finally:
        httpx.post(f"{s3_server}/moto-api/reset-auth", content=b"1000000000").raise_for_status()
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "refused the credentials" in r.stderr and "AWS_ACCESS_KEY_ID" in r.stderr


def test_policy_server_names_a_missing_checkpoint_object(s3_server, bucket_home):
    r = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "--checkpoint", f"{bucket_home}/runs/none/best.pt"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "no such object" in r.stderr and "Traceback" not in r.stderr, r.stderr
