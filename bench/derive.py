"""Derivation speed: the wall time of `factory datasets derive` rules on a published version, and
what each rule does to the entropy measures.

    python bench/derive.py --home H --version v3 [--repeat 2]

The version is copied into a temporary home first (the benchmark publishes nothing into H).
Rules: keep the lowest-entropy half; drop demos with a negative-progress segment; drop
negative-progress chunks; merge the version with its own lowest-entropy half, weights 1:3.
Each rule runs `repeat` times (the first publishes, the others find the published version and
return it: that time is also reported). Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from factory.data.store import Store  # noqa: E402
from schemas.derive import ChunkFilter, DemoFilter, DeriveRule, KeepRule  # noqa: E402
from schemas.manifest import load_manifest  # noqa: E402
from workers.derive import derive  # noqa: E402


def figures(man) -> dict:
    e = man.entropy
    return {
        "demos": man.num_demos,
        "steps": man.num_steps,
        "velocity_linear": e.velocity_linear.mean,
        "velocity_angular": e.velocity_angular.mean,
        "progress_entropy": e.progress.entropy,
        "negative_fraction": e.progress.negative_fraction,
        "regrasp": e.regrasp.mean,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--home", required=True)
    ap.add_argument("--version", required=True)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    src = Store(args.home)
    with tempfile.TemporaryDirectory() as tmp:
        shutil.copytree(src.path(args.version), Path(tmp) / "datasets" / "v1")
        store = Store(tmp)
        out = {"source": {"version": args.version, **figures(load_manifest(store, "v1"))}}
        half = DeriveRule(sources=["v1"], keep=KeepRule(measure="entropy", fraction=0.5))
        rules = {
            "lowest_entropy_half": half,
            "no_negative_segment": DeriveRule(
                sources=["v1"], where=[DemoFilter(measure="negative_segments", op="==", value=0)]
            ),
            "no_negative_chunk": DeriveRule(
                sources=["v1"], where_chunk=[ChunkFilter(measure="progress", op=">=", value=0)]
            ),
        }
        for name, rule in rules.items():
            times = []
            for _ in range(args.repeat):
                t = time.perf_counter()
                res = derive(rule, store=store)
                times.append(round(time.perf_counter() - t, 3))
            out[name] = {"version": res.version, "seconds": times, **figures(res.manifest)}
            print(f"{name}: {res.version}, {res.manifest.num_demos} demos, {times[0]:.2f} s (again {times[1:]} s)")
        merged_rule = DeriveRule(sources=["v1", out["lowest_entropy_half"]["version"]], weights=[1.0, 3.0])
        t = time.perf_counter()
        res = derive(merged_rule, store=store)
        out["merge_with_half_1_3"] = {
            "version": res.version,
            "seconds": [round(time.perf_counter() - t, 3)],
            **figures(res.manifest),
        }
        print(f"merge: {res.version}, {res.manifest.num_demos} demos, {out['merge_with_half_1_3']['seconds'][0]:.2f} s")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
