"""Derived dataset versions (workers/derive.py): filters, ranks, merges, weights and lineage, on
local and bucket homes; jobs from explicit start states; the stall rule DAgger plans from."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError
from shared_artefacts import copy_version

from factory.data.store import Store, remove_tree
from schemas.derive import DemoFilter, DeriveRule, KeepRule
from workers.derive import DeriveRefused, derive


def cli(*args):
    return subprocess.run([sys.executable, "-m", "api.cli", *args], capture_output=True, text=True)


@pytest.fixture
def home(tiny_dataset, tmp_path):
    store, version = tiny_dataset
    return copy_version(store, version, tmp_path / "home")


def test_keep_the_lowest_entropy_demo_with_its_lineage(home):
    src = home.manifest("v1")
    res = derive(DeriveRule(sources=["v1"], keep=KeepRule(measure="entropy", fraction=0.5)), store=home)
    man = res.manifest
    assert res.version == "v2" and not res.already_published and home.verify("v2") == []
    # The lineage names the source as it was, the rule, and what it dropped.
    lin = man.lineage
    assert lin.sources[0].version == "v1" and lin.sources[0].manifest_sha256 == home.manifest_sha256("v1")
    assert lin.sources[0].data_identity_sha256 == src["data_identity_sha256"] and lin.sources[0].selected == 1
    assert lin.rule.keep.measure == "entropy" and lin.dropped == {"keep the lowest 0.5 by entropy": 1}
    assert man.job is None and man.num_demos == 1 and man.num_demos_attempted == 2
    # The kept demo is the one whose own velocity samples are the less surprising, copied whole.
    from factory.tasks import get_task
    from workers.derive import _read, candidates

    cands = candidates(get_task(src["task"]), lin.rule, [_read(home, "v1")])
    lowest = min(range(2), key=lambda i: cands[i].measures["entropy"])
    rec = man.demos[0]
    assert (rec.source, rec.source_demo) == (0, lowest)
    assert rec.demo_seed == src["demos"][lowest]["demo_seed"] and rec.num_steps == src["demos"][lowest]["num_steps"]
    g1, g2 = home.open("v1"), home.open("v2")
    ends = g1["meta/episode_ends"][:]
    own = g1["meta/episode_demo"][:]
    starts = np.concatenate([[0], ends[:-1]])
    rows = np.concatenate([np.arange(starts[e], ends[e]) for e in np.flatnonzero(own == lowest)])
    np.testing.assert_array_equal(g2["data/action"][:], g1["data/action"][:][rows])
    assert g2["meta/demo_seed"][:].tolist() == [src["demos"][lowest]["demo_seed"]]
    # Deriving again publishes nothing new: the same version.
    again = derive(DeriveRule(sources=["v1"], keep=KeepRule(measure="entropy", fraction=0.5)), store=home)
    assert again.already_published and again.version == "v2" and home.versions() == ["v1", "v2"]
    # `datasets show` and `datasets list` say where it came from.
    r = cli("datasets", "show", "v2", "--home", str(home.home))
    assert r.returncode == 0 and "lineage: from v1; keep the lowest 0.5 by entropy" in r.stdout
    assert "v1: 1 of 2 demos kept" in r.stdout
    r = cli("datasets", "list", "--home", str(home.home))
    assert "derived from v1" in r.stdout.splitlines()[2]


def test_derive_is_deterministic_across_homes(home, tiny_dataset, tmp_path):
    store, version = tiny_dataset
    other = copy_version(store, version, tmp_path / "other")
    rule = DeriveRule(sources=["v1"], where=[DemoFilter(measure="negative_segments", op="<=", value=5)])
    a, b = derive(rule, store=home), derive(rule, store=other)
    assert a.manifest.data_identity_sha256 == b.manifest.data_identity_sha256
    assert a.manifest.files == b.manifest.files  # every array chunk and views.json, byte for byte
    # Another rule is another identity.
    c = derive(DeriveRule(sources=["v1"], where=[DemoFilter(measure="steps", op=">=", value=1)]), store=home)
    assert c.manifest.data_identity_sha256 != a.manifest.data_identity_sha256


def test_the_lowest_attempts_are_what_a_smaller_job_publishes(home):
    """A size control for a filter: the first half by attempt is the demos a job of the same seed
    and half the demos takes (it takes its first accepted attempts)."""
    src = home.manifest("v1")
    first = derive(DeriveRule(sources=["v1"], keep=KeepRule(measure="attempt", fraction=0.5)), store=home).manifest
    assert [d.source_demo for d in first.demos] == [0]
    assert first.demos[0].attempt == min(d["attempt"] for d in src["demos"])
    later = derive(
        DeriveRule(sources=["v1"], where=[DemoFilter(measure="attempt", op=">", value=src["demos"][0]["attempt"])]),
        store=home,
    ).manifest
    assert [d.source_demo for d in later.demos] == [1]


def test_a_rule_that_selects_nothing_is_refused_in_one_line(home):
    r = cli("datasets", "derive", "v1", "--where", "success == false", "--home", str(home.home))
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "selects none of the 2 demos of v1" in r.stderr and "success == false" in r.stderr
    assert (
        home.versions() == ["v1"] and not (home.home / "staging").exists() or not any((home.home / "staging").iterdir())
    )
    for bad, word in (
        (["--where", "bogus == 1"], "--where"),
        (["--where", "steps => 3"], "--where"),
        (["--where", "success == 3"], "true or false"),
        (["--keep-lowest", "entropy"], "MEASURE:FRACTION"),
        (["--keep-lowest", "entropy:1.5"], "--keep-lowest"),
        (["--weights", "1:2"], "--weights"),
    ):
        r = cli("datasets", "derive", "v1", *bad, "--home", str(home.home))
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and word in r.stderr, (bad, r.stderr)
    r = cli("datasets", "derive", "v7", "--home", str(home.home))
    assert r.returncode == 2 and "v7 not found" in r.stderr


def test_merge_weights_and_the_trainer_samples_by_them(home, tmp_path):
    from trainer.config import preset
    from trainer.mix import MixedSampler
    from trainer.train import Trainer

    half = derive(DeriveRule(sources=["v1"], keep=KeepRule(measure="steps", fraction=0.5)), store=home)
    merged = derive(DeriveRule(sources=["v1", half.version], weights=[1.0, 3.0]), store=home).manifest
    assert merged.num_demos == 3 and [d.source for d in merged.demos] == [0, 0, 1]
    assert [s.weight for s in merged.lineage.sources] == [1.0, 3.0]
    assert home.verify(merged.version) == []
    tr = Trainer(home, merged.version, preset("tiny", seed=1, epochs=1), tmp_path / "run", {"code_version": {}})
    assert isinstance(tr.train, MixedSampler)
    np.testing.assert_allclose(tr.train.p, [0.25, 0.75])
    assert tr.meta["data_identity_sha256"] == merged.data_identity_sha256


def test_merging_different_tasks_or_settings_is_refused(home, tiny_hand_dataset, tmp_path):
    hstore, hversion = tiny_hand_dataset
    shutil.copytree(hstore.path(hversion), home.datasets / "v2")  # (its manifest still says v1: fine here)
    with pytest.raises(
        DeriveRefused, match="task allegro_hand_yaw, v1 iiwa_bimanual: a derived version holds one task"
    ):
        derive(DeriveRule(sources=["v1", "v2"]), store=home)
    r = cli("datasets", "derive", "v1", "v2", "--home", str(home.home))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "holds one task" in r.stderr
    assert home.versions() == ["v1", "v2"]


def test_chunk_filter_keeps_transit_chunks_and_drops_contact_chunks(home):
    res = derive(
        DeriveRule.model_validate(
            {"sources": ["v1"], "where_chunk": [{"measure": "progress", "op": ">", "value": 1e6}]}
        ),
        store=home,
    )
    g1, g2 = home.open("v1"), home.open(res.version)
    ends, ce = g1["meta/episode_ends"][:], g1["meta/episode_contact_end"][:]
    starts = np.concatenate([[0], ends[:-1]])
    transit = ce <= starts  # chunks without contact
    assert int(np.sum((ends - starts)[transit])) == res.manifest.num_steps == g2["data/action"].shape[0]
    assert res.manifest.entropy.progress.values == []  # no contact segment is left
    assert home.verify(res.version) == []


def test_a_derived_version_survives_the_removal_of_its_source(home):
    res = derive(DeriveRule(sources=["v1"]), store=home)
    remove_tree(home.path("v1"))
    assert home.versions() == [res.version] and home.verify(res.version) == []
    assert home.open(res.version)["data/action"].shape[0] == res.manifest.num_steps


def test_derive_on_a_bucket_home_and_gc_of_its_source(s3_server, bucket_home, tiny_dataset):
    """A local version copied into a bucket home, derived there; then its source's ref is deleted
    and gc collects the source's objects: the derived version still verifies."""
    import boto3

    from factory.data.bucket import BucketStore
    from factory.data.store import open_store

    store, version = tiny_dataset
    bucket = open_store(bucket_home)
    assert isinstance(bucket, BucketStore)
    # Publish a copy of the local version through the bucket's own commit protocol.
    staging = bucket.create_staging("job-0123456789ab")
    client = boto3.client("s3", endpoint_url=s3_server, region_name="us-east-1")
    prefix = bucket_home.removeprefix("s3://factory-test/")
    root = store.path(version)
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_file() and rel != "manifest.json":
            client.put_object(Bucket="factory-test", Key=f"{prefix}/{staging.object_prefix}/{rel}", Body=p.read_bytes())
    man = {
        k: v
        for k, v in store.manifest(version).items()
        if k not in ("files", "version", "format_version", "size_bytes")
    }
    assert bucket.publish(staging, man) == "v1"
    staging.release()
    assert bucket.verify("v1") == []
    res = derive(DeriveRule(sources=["v1"], keep=KeepRule(measure="entropy", fraction=0.5)), store=bucket)
    assert res.version == "v2" and bucket.verify("v2") == []
    source_prefix = bucket.ref("v1")["prefix"]
    client.delete_object(Bucket="factory-test", Key=f"{prefix}/refs/v1.json")
    fresh = open_store(bucket_home)
    removed = fresh.gc(grace_s=0)
    assert any(source_prefix in r for r in removed)
    assert fresh.versions() == ["v2"] and fresh.verify("v2") == []


def test_explicit_starts_are_checked_recorded_and_planned_from(tiny_dataset, ray_info, tmp_path):
    from schemas.job import JobSpec
    from workers.job import run_job

    with pytest.raises(ValidationError) as e:
        JobSpec(num_demos=1, starts=[[0.5, 0.0, 0.0], [5.0, 0.0, 0.0]])
    assert e.value.errors()[0]["loc"] == ("starts",) and "starts[1]" in str(e.value) and "pose bounds" in str(e.value)
    with pytest.raises(ValidationError, match="starts\\[0\\] has 2 numbers"):
        JobSpec(num_demos=1, starts=[[0.5, 0.0]])
    # Through the service: a 422 naming the field.
    from api.app import create_app

    with TestClient(create_app(tmp_path / "svc", max_running=0)) as client:
        r = client.post("/jobs", json={"num_demos": 1, "starts": [[9.0, 0.0, 0.0]]})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "starts"]
    # A job from a given state (an object pose and joints, as a closed-loop evaluation records it).
    store, version = tiny_dataset
    g = store.open(version)
    state = np.concatenate([g["data/object_pose"][40], g["data/robot_q"][40]]).astype(float).tolist()
    spec = JobSpec(num_demos=1, seed=5, shard_size=1, workers=1, starts=[state])
    res = run_job(spec, tmp_path / "starts")
    rec = res.manifest.demos[0]
    np.testing.assert_allclose(rec.start, np.asarray(state, np.float32).astype(float), atol=1e-6)
    out = Store(tmp_path / "starts").open(res.version)
    np.testing.assert_allclose(out["plan/object_pose"][0], state[:3], atol=1e-5)
    assert "starts" in res.manifest.job.data_identity()
    # The CLI reads them from a file (an object with a "starts" list, as `factory dagger` writes).
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"starts": [[0.5, 0.0, 0.0, 1.0]]}))
    r = cli("generate", "--num-demos", "1", "--starts", str(bad), "--home", str(tmp_path / "cli"))
    assert r.returncode == 2 and r.stderr.startswith("factory generate: error: --starts:") and "starts[0]" in r.stderr


def test_the_stall_rule_takes_the_closest_state_of_each_failed_episode():
    from factory.sim.evaluation import EvalResult, stall_states
    from factory.tasks import get_task

    task = get_task("iiwa_bimanual")
    n_q = len(task.park)
    g = np.asarray(task.goal, float)

    def traj(dists):
        s = np.zeros((len(dists), 3 + n_q))
        s[:, :3] = g + np.array([[d, 0.0, 0.0] for d in dists])
        s[:, 3:] = task.park
        return s

    failed = traj([0.15, 0.1, 0.05, 0.08, 0.12])  # pushed toward the goal, then away
    never = traj([0.1, 0.11, 0.13])  # never improved on its start
    ok = traj([0.1, 0.0])
    res = EvalResult(np.array([False, True, False]), np.zeros(3), np.zeros(3), [failed, ok, never], 0.0)
    states, which = stall_states(res, task)
    assert which.tolist() == [0, 2]
    np.testing.assert_allclose(states[0], failed[2])
    np.testing.assert_allclose(states[1], never[0])


def test_dagger_rounds_plan_from_stall_states_and_merge_with_lineage(home, ray_info, tmp_path):
    from api.dagger import DaggerConfig, run_dagger
    from schemas.manifest import load_manifest

    cfg = DaggerConfig(
        rounds=1,
        preset="tiny",
        epochs=1,
        collect_episodes=2,
        heldout_episodes=2,
        corrections=1,
        workers=1,
        time_limit=8.0,
    )
    reports = run_dagger(home, "v1", cfg, tmp_path / "dagger", say=lambda line: None)
    assert [r.round for r in reports] == [0, 1]
    r0, r1 = reports
    # A 1-epoch policy fails both episodes; a failure whose closest state left the pose bounds
    # has no stall state to plan from (STALL_RULE), so there are one or two.
    assert r0.version == "v1" and r0.collect_failures == 2 and 1 <= r0.stall_states <= 2
    assert r0.corrections == 1 and r1.version == r0.next_version and r1.demos == 3
    # The corrections were planned from the recorded stall states, and the merge names its sources.
    corr = load_manifest(home, r0.corrections_version)
    assert corr.job.starts is not None and corr.demos[0].start == corr.job.starts[0]
    merged = load_manifest(home, r0.next_version)
    assert [s.version for s in merged.lineage.sources] == ["v1", r0.corrections_version]
    assert home.verify(r0.next_version) == []
    doc = json.loads((tmp_path / "dagger" / "dagger.json").read_text())
    assert len(doc["rounds"]) == 2 and "smallest" in doc["stall_rule"]
    # Both rounds were evaluated on the same held-out start states, and trained the same steps.
    assert all(r["heldout"]["episodes"] == 2 for r in doc["rounds"])


def test_dagger_refuses_what_it_cannot_run(home, tiny_hand_dataset, tmp_path):
    r = cli("dagger", "--dataset", "v1", "--rounds", "0", "--home", str(home.home))
    assert r.returncode == 2 and "--rounds must be at least 1" in r.stderr
    r = cli("dagger", "--dataset", "v1", "--eval-seed", "7001", "--home", str(home.home))
    assert r.returncode == 2 and "held-out seed" in r.stderr
    hstore, hversion = tiny_hand_dataset
    r = cli("dagger", "--dataset", hversion, "--home", str(hstore.home))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "plans from any state" in r.stderr


def test_trainer_eval_records_stall_states_a_job_accepts(tiny_checkpoint, tmp_path):
    from api.cli import _read_starts
    from schemas.job import JobSpec

    out = tmp_path / "stalls.json"
    r = subprocess.run(
        [sys.executable, "-m", "trainer.cli", "eval", "--checkpoint", str(tiny_checkpoint), "--episodes", "2"]
        + ["--seed", "3", "--time-limit", "5", "--json", "--starts-out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout.splitlines()[-1])
    doc = json.loads(out.read_text())
    assert m["stall_states"] == len(doc["starts"]) == m["failures"] == 2 and doc["episodes"] == [0, 1]
    assert doc["seed"] == 3 and "smallest" in doc["rule"] and len(doc["starts"][0]) == 9
    starts, problem = _read_starts(str(out))
    assert problem is None and JobSpec(num_demos=2, starts=starts).starts == doc["starts"]
