"""Dataset generation speed on the embedded Ray: demos per minute with 1 and 2 workers, the
speed-up, and the wall time of a full 100-demo greedy dataset.

    python bench/generate.py [--num-demos 40] [--full-demos 100] [--planner greedy] [--seed 0]

The same job runs with 1 and then 2 workers into fresh home folders; the published data of the
two must be byte-identical (reported as `identical`). Times exclude Ray's start-up (about 3 s,
paid once per process). Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cluster.ray_runtime import ensure_ray  # noqa: E402
from factory.data.store import Store  # noqa: E402
from schemas.job import JobSpec  # noqa: E402
from schemas.manifest import Manifest  # noqa: E402
from workers.job import run_job  # noqa: E402


def timed_job(spec: JobSpec, home: Path) -> tuple[float, Manifest, Store]:
    store = Store(home)
    t = time.perf_counter()
    res = run_job(spec, home)
    wall = time.perf_counter() - t
    return wall, res.manifest, store


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num-demos", type=int, default=40)
    ap.add_argument("--full-demos", type=int, default=100, help="0 skips the full-size run")
    ap.add_argument("--planner", default="greedy")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--full-home", default=None, help="publish the full-size dataset here (default: a temp folder)")
    args = ap.parse_args()

    root = Path(tempfile.mkdtemp(prefix="cf-bench-"))
    ensure_ray(root, num_cpus=2)
    out = {"planner": args.planner, "num_demos": args.num_demos}
    files = {}
    for workers in (1, 2):
        spec = JobSpec(planner=args.planner, num_demos=args.num_demos, seed=args.seed, workers=workers)
        wall, man, store = timed_job(spec, root / f"w{workers}")
        dpm = 60.0 * man.num_demos_attempted / wall
        files[workers] = man.files
        out[f"demos_per_minute_{workers}_worker" + ("s" if workers > 1 else "")] = round(dpm, 2)
        out[f"wall_s_{workers}"] = round(wall, 1)
        print(
            f"{workers} worker(s): {man.num_demos} demos ({man.num_demos_attempted} attempted) in "
            f"{wall:.1f} s = {dpm:.1f} demos/min",
            flush=True,
        )
    out["speedup"] = round(out["demos_per_minute_2_workers"] / out["demos_per_minute_1_worker"], 3)
    out["identical"] = files[1] == files[2]
    print(f"speed-up 2 workers over 1: {out['speedup']:.2f}x; published data identical: {out['identical']}")
    if args.full_demos:
        spec = JobSpec(planner=args.planner, num_demos=args.full_demos, seed=args.seed, workers=2)
        wall, man, _ = timed_job(spec, Path(args.full_home) if args.full_home else root / "full")
        out["full_demos"] = args.full_demos
        out["full_wall_s"] = round(wall, 1)
        out["full_attempted"] = man.num_demos_attempted
        print(
            f"{args.full_demos} {args.planner} demos with 2 workers: {wall:.1f} s "
            f"({wall / 60:.1f} min, {man.num_demos_attempted} attempted), published as {man.version}"
        )
    print(f"(data left in {root})")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
