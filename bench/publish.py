"""Publish and verify throughput to a local folder and to an S3 bucket on loopback, for the same
job's arrays; then training samples/s with 1 and 2 Ray Train CPU workers on that version.

    python bench/publish.py --source-home /path/home --version v1 [--repeats 3] [--train]

The bucket is moto's S3 server on 127.0.0.1 (pure Python: it is the slow end of S3-compatible
servers, so the bucket figures are a floor, not what AWS S3 or MinIO give). Without
--source-home a 4-demo job is generated first. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from factory.data.format import FORMAT_VERSION, VIEWS
from factory.data.store import open_store, write_layout  # noqa: E402


def start_s3() -> str:
    import logging

    import boto3
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    endpoint = f"http://{host}:{port}"
    os.environ.update(
        AWS_ENDPOINT_URL=endpoint,
        AWS_ALLOW_HTTP="true",
        AWS_REGION="us-east-1",
        AWS_ACCESS_KEY_ID="bench",
        AWS_SECRET_ACCESS_KEY="bench-secret",
    )
    boto3.client("s3", endpoint_url=endpoint, region_name="us-east-1").create_bucket(Bucket="bench")
    return endpoint


def read_version(home: str, version: str):
    """The version's arrays by group, its views and its manifest (what the job had in memory),
    read straight from a local home's folder, so that older formats serve as a source too."""
    import zarr

    root = Path(home) / "datasets" / version
    groups = {}
    for name in ("data", "meta", "plan"):
        sub = zarr.open_group(root / name, mode="r")
        groups[name] = {k: np.asarray(a[:]) for k, a in sub.arrays()}
    views = json.loads((root / VIEWS).read_text()) if (root / VIEWS).exists() else {}
    return groups, views, json.loads((root / "manifest.json").read_text())


def publish_once(home, groups, views, manifest) -> tuple[str, float, float]:
    store = open_store(home)
    body = {k: v for k, v in manifest.items() if k not in ("files", "version", "format_version", "size_bytes")}
    meta = {k: v for k, v in groups["meta"].items() if k in ("episode_ends", "episode_demo", "episode_contact_end")}
    extra = {k: v for k, v in groups["meta"].items() if k not in meta}
    t0 = time.perf_counter()
    st = store.create_staging(f"bench-{time.monotonic_ns()}")
    write_layout(st.dataset, groups["data"], meta, groups["plan"], extra)
    st.write_document(VIEWS, views)
    version = store.publish(st, body)
    st.release()
    t_pub = time.perf_counter() - t0
    t0 = time.perf_counter()
    problems = open_store(home).verify(version)
    t_ver = time.perf_counter() - t0
    assert not problems, problems
    return version, t_pub, t_ver


def train_rate(home: str, version: str, workers: int, windows: int) -> float:
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-m", "trainer.cli", "--dataset", version, "--home", home, "--preset", "cpu"]
        cmd += ["--epochs", "1", "--windows-per-epoch", str(windows), "--workers", str(workers), "--threads", "1"]
        cmd += ["--out", out, "--device", "cpu"]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            raise SystemExit(r.stderr[-3000:])
        log = [json.loads(x) for x in (Path(out) / "train_log.jsonl").read_text().splitlines()]
        return float(log[-1]["samples_per_s"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--source-home", default=None)
    p.add_argument("--version", default="v1")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--train", action="store_true", help="also measure training samples/s for 1 and 2 workers")
    p.add_argument("--windows", type=int, default=6400, help="training windows in the measured epoch")
    args = p.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-publish-"))
    if args.source_home is None:
        from schemas.job import JobSpec
        from workers.job import run_job

        args.source_home = str(work / "source")
        args.version = run_job(JobSpec(num_demos=4, seed=0, workers=2), args.source_home).version
    groups, views, manifest = read_version(args.source_home, args.version)
    endpoint = start_s3()
    demos, size = manifest["num_demos"], manifest["size_bytes"]
    rows = {}
    for name, home in (("local", str(work / "local")), ("bucket", "s3://bench/home")):
        pubs, vers = [], []
        for _ in range(args.repeats):
            _, t_pub, t_ver = publish_once(home, groups, views, manifest)
            pubs.append(t_pub)
            vers.append(t_ver)
        t_pub, t_ver = float(np.median(pubs)), float(np.median(vers))
        rows[name] = {
            "publish_s": round(t_pub, 3),
            "publish_MB_per_s": round(size / 1e6 / t_pub, 2),
            "publish_demos_per_min": round(60 * demos / t_pub, 1),
            "verify_s": round(t_ver, 3),
            "verify_MB_per_s": round(size / 1e6 / t_ver, 2),
        }
        print(
            f"{name:6}  publish {t_pub:6.2f} s ({rows[name]['publish_MB_per_s']:6.1f} MB/s, "
            f"{rows[name]['publish_demos_per_min']:7.0f} demos/min)   verify {t_ver:6.2f} s "
            f"({rows[name]['verify_MB_per_s']:6.1f} MB/s)   median of {args.repeats}"
        )
    result = {
        "source": f"{args.source_home} {args.version}",
        "num_demos": demos,
        "size_bytes": size,
        "files": len(manifest["files"]),
        "s3_endpoint": f"moto {endpoint}",
        **rows,
    }
    if args.train:
        train_home, train_version = "s3://bench/home", "v1"
        if manifest.get("format_version") != FORMAT_VERSION:  # an older source: train on a fresh 4-demo job
            from schemas.job import JobSpec
            from workers.job import run_job

            train_home = "s3://bench/train"
            train_version = run_job(JobSpec(num_demos=4, seed=0, workers=2), train_home).version
        result["train_dataset"] = f"{train_home} {train_version}"
        for w in (1, 2):
            rate = train_rate(train_home, train_version, w, args.windows)
            result[f"train_samples_per_s_{w}_workers"] = rate
            print(f"training, cpu preset, {w} worker(s) x 1 thread: {rate:.0f} samples/s")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
