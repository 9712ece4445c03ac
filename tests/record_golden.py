"""Record the golden files of the same-seeds-same-bytes tests again, after a change that is meant
to change the bytes (say so in the commit and in docs/testing.md):

    .venv/bin/python tests/record_golden.py "why the bytes changed"

tests/data/golden_tiny_job.json: the sha256 of every array file of the tiny job (JobSpec(num_demos=2,
seed=3, shard_size=1), 2 workers on the embedded Ray). tests/data/golden_rrt_plan.json: the sha256 of
contact_rrt(RRTConfig(max_nodes=150))'s segments on IiwaBimanual from start_state(default_rng(7)).
Each records the CPU features and the numeric packages it was made with; the tests skip where
those differ (floating point may then differ too). Run it from a clean checkout: the commit is
recorded.
"""

from __future__ import annotations

import hashlib
import json
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

DATA = Path(__file__).resolve().parent / "data"
NUMERIC = ("numpy", "mujoco", "pin", "coal", "proxsuite", "scipy")


def cpu_features() -> list[str]:
    from numpy._core._multiarray_umath import __cpu_features__

    return sorted(k for k, on in __cpu_features__.items() if on)


def rrt_plan_sha256() -> tuple[list[str], str]:
    from factory.contact import ContactModel
    from factory.planning.rrt import RRTConfig, contact_rrt
    from factory.sim.demo import start_state
    from factory.tasks import get_task

    task = get_task("iiwa_bimanual")
    cm = ContactModel(task.scene)
    rng = np.random.default_rng(7)
    plan = contact_rrt(cm, task, start_state(cm, task, rng), rng, RRTConfig(max_nodes=150))
    h = hashlib.sha256()
    for seg in plan.segments:
        h.update(seg.kind.encode())
        h.update(np.ascontiguousarray(seg.q).tobytes())
        h.update(np.ascontiguousarray(seg.u).tobytes())
    return [s.kind for s in plan.segments], h.hexdigest()


def main() -> int:
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    why = sys.argv[1]
    from cluster.ray_runtime import ensure_ray
    from factory.data.provenance import code_version
    from schemas.job import JobSpec
    from workers.job import run_job

    spec = JobSpec(num_demos=2, seed=3, shard_size=1, workers=2)
    with tempfile.TemporaryDirectory(prefix="cf-golden-") as tmp:
        ensure_ray(Path(tmp), num_cpus=2)
        man = run_job(spec, Path(tmp) / "home").manifest
    version = code_version()
    commit = version["git_commit"]
    # The same files as the recording before (the array files and their zarr.json; not the
    # manifest or views, which hold times and versions).
    keys = json.loads((DATA / "golden_tiny_job.json").read_text())["files"]
    tiny = {
        "about": f"sha256 of every array file of the tiny job (JobSpec(num_demos=2, seed=3, shard_size=1)) "
        f"as published by commit {commit[:7]}: {why}; the same seeds must give the same bytes",
        "recorded_with": {
            "code_version": version,
            "cpu_features": cpu_features(),
            "packages": dict(sorted(man.packages.items())),
            "platform": platform.platform(),
        },
        "spec": {"num_demos": 2, "seed": 3, "shard_size": 1},
        "files": {k: man.files[k] for k in keys},
    }
    segments, sha = rrt_plan_sha256()
    rrt = {
        "about": "sha256 of the segments (kind, q, u) of contact_rrt(RRTConfig(max_nodes=150)) on IiwaBimanual "
        f"from start_state(default_rng(7)), recorded by commit {commit[:7]}: {why}",
        "recorded_with": {"cpu_features": cpu_features(), "packages": {k: man.packages.get(k) for k in NUMERIC}},
        "segments": segments,
        "sha256": sha,
    }
    (DATA / "golden_tiny_job.json").write_text(json.dumps(tiny, indent=1) + "\n")
    (DATA / "golden_rrt_plan.json").write_text(json.dumps(rrt, indent=1) + "\n")
    print(f"recorded: tiny job {len(tiny['files'])} files, Contact-RRT plan {sha[:12]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
