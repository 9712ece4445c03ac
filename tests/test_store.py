"""The dataset store: atomic publish under a killed writer, immutability, verify, concurrent committers."""

import json
import os
import stat
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from factory.data.format import FORMAT_VERSION, StoreError
from factory.data.store import Store, write_layout

WRITER = textwrap.dedent("""
    import sys, numpy as np
    from factory.data.store import open_store, write_layout
    store = open_store(sys.argv[1])  # a folder, or s3://bucket/prefix (tests/test_bucket.py)
    st = store.create_staging(sys.argv[2])
    n = 50
    write_layout(st.dataset, {"object_pose": np.ones((n, 3), np.float32)},
                 {"episode_ends": np.array([n], np.int64)}, {"object_pose": np.ones((n, 3), np.float32)})
    print(store.publish(st, {"task": "t"}))
    st.release()
""")


def publish_in_subprocess(home, job, failpoint=None):
    env = {**os.environ, "FACTORY_FAILPOINT": failpoint or ""}
    return subprocess.run([sys.executable, "-c", WRITER, str(home), job], env=env, capture_output=True, text=True)


def tiny_version(store, job="job", n=20):
    st = store.create_staging(job)
    rng = np.random.default_rng(0)
    write_layout(
        st.dataset,
        {"object_pose": rng.random((n, 3)).astype(np.float32)},
        {"episode_ends": np.array([n // 2, n], np.int64)},
        {"object_pose": np.zeros((n, 3), np.float32)},
    )
    st.write_document("views.json", {"note": job})
    v = store.publish(st, {"task": "t", "note": job})
    st.release()
    return v


@pytest.mark.parametrize("point", ["publish:before_manifest", "publish:after_manifest", "publish:after_rename"])
def test_killed_writer_leaves_old_versions_or_the_complete_new_one(tmp_path, point):
    store = Store(tmp_path)
    tiny_version(store, "first")
    r = publish_in_subprocess(tmp_path, "killed", point)
    assert r.returncode == -9, r.stderr  # SIGKILL at the failpoint
    if point == "publish:after_rename":
        assert store.versions() == ["v1", "v2"] and store.verify("v2") == []  # committed before the kill
    else:
        assert store.versions() == ["v1"]
        assert not (tmp_path / "datasets" / "v2").exists()
    assert store.verify("v1") == []
    # The dead writer's staging is removed by the next run, which then publishes normally.
    assert store.clean_staging() == ["killed"]
    assert not (tmp_path / "staging" / "killed").exists()
    r = publish_in_subprocess(tmp_path, "next")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == store.versions()[-1]


def test_live_staging_is_not_cleaned(tmp_path):
    store = Store(tmp_path)
    st = store.create_staging("running")
    assert Store(tmp_path).clean_staging() == []
    with pytest.raises(StoreError, match="already running"):
        Store(tmp_path).create_staging("running")
    st.release()
    assert not (tmp_path / "staging" / "running").exists()


def test_published_version_is_read_only_and_verified(tmp_path):
    store = Store(tmp_path)
    v = tiny_version(store)
    root = store.path(v)
    for p in [root, *root.rglob("*")]:
        assert not p.stat().st_mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH), p
    assert store.verify(v) == []
    man = store.manifest(v)
    assert man["version"] == v and man["format_version"] == FORMAT_VERSION
    # Every data file is hashed; the group's attributes are the manifest without the hashes.
    assert "data/object_pose/c/0/0" in man["files"]
    attrs = json.loads((root / "zarr.json").read_text())["attributes"]
    assert attrs == {k: x for k, x in man.items() if k != "files"}


def test_verify_catches_a_flipped_byte_and_a_stray_file(tmp_path):
    store = Store(tmp_path)
    v = tiny_version(store)
    chunk = store.path(v) / "data" / "object_pose" / "c" / "0" / "0"
    chunk.chmod(0o644)
    b = bytearray(chunk.read_bytes())
    b[len(b) // 2] ^= 0x01
    chunk.write_bytes(bytes(b))
    assert store.verify(v) == ["data/object_pose/c/0/0: sha256 mismatch"]
    (store.path(v) / "data").chmod(0o755)
    (store.path(v) / "data" / "extra").write_text("x")
    assert "data/extra: not in the manifest" in store.verify(v)


def test_concurrent_committers_get_distinct_versions(tmp_path):
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", WRITER, str(tmp_path), f"job{i}"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(4)
    ]
    outs = [p.communicate()[0].strip() for p in procs]
    assert all(p.returncode == 0 for p in procs)
    assert sorted(outs, key=lambda v: int(v[1:])) == ["v1", "v2", "v3", "v4"]
    assert Store(tmp_path).versions() == ["v1", "v2", "v3", "v4"]


@pytest.mark.parametrize("bad", ["v0", "v-1", "latest/..", "../v1", "v1/../v2", "", "V1"])
def test_bad_version_names_are_refused(tmp_path, bad):
    with pytest.raises(StoreError, match="bad dataset version"):
        Store(tmp_path).path(bad)


def test_unknown_version_names_the_known_ones(tmp_path):
    store = Store(tmp_path)
    tiny_version(store)
    with pytest.raises(StoreError, match=r"v99 not found .*published versions: v1"):
        store.path("v99")


def test_home_from_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("FACTORY_HOME", str(tmp_path / "h"))
    assert Store().home == tmp_path / "h"
    monkeypatch.delenv("FACTORY_HOME")
    monkeypatch.chdir(tmp_path)
    assert Store().home == tmp_path / "factory-data"
