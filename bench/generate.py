"""Dataset generation speed: demos per minute with 1 and 2 workers on the embedded Ray, and 2
workers on a two-node Ray cluster on loopback; the parallel efficiency; the wall time of a full
100-demo greedy dataset.

    python bench/generate.py [--num-demos 40] [--full-demos 100] [--planner greedy] [--seed 0]
                             [--cluster] [--task iiwa_bimanual]

The same job runs with 1 and then 2 workers into fresh home folders; the published data of the
two must be byte-identical (reported as `identical`). `--cluster` runs it once more with 2
workers on a head and a worker node of 1 CPU each (cluster.loopback: real `ray start` nodes on
127.0.0.1, shards scheduled across both), through `factory generate` with RAY_ADDRESS set, and
checks its bytes too. Rates are of the job's own wall time (the manifest's
generation.wall_seconds: from the first shard to the manifest; Ray's start, about 2 s once per
process, is not in it). Parallel efficiency: the 2-worker rate over twice the 1-worker rate,
both counting accepted demos. The load average at start and end is printed. Last line: one JSON
object.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.jobs import generate_command  # noqa: E402
from bench.machine import load  # noqa: E402
from cluster.ray_runtime import ensure_ray  # noqa: E402
from factory.data.store import Store  # noqa: E402
from schemas.job import JobSpec  # noqa: E402
from schemas.manifest import Manifest  # noqa: E402
from workers.job import run_job  # noqa: E402


def timed_job(spec: JobSpec, home: Path) -> tuple[float, Manifest, Store]:
    store = Store(home)
    res = run_job(spec, home)
    return res.manifest.generation.wall_seconds, res.manifest, store


def cluster_job(args, home: Path, work: Path) -> tuple[float, Manifest]:
    """The job with 2 workers on a two-node loopback cluster (one CPU per node), as a user runs it."""
    import subprocess

    from cluster.loopback import loopback_cluster

    with loopback_cluster(work, nodes=2, cpus_per_node=1) as c:
        cmd = generate_command(args.task, args.planner, args.num_demos, args.seed, 2, "--home", str(home), "--quiet")
        p = subprocess.run(cmd, env=c.env, capture_output=True, text=True, cwd=Path(__file__).resolve().parent.parent)
        if p.returncode != 0:
            raise SystemExit(f"generate.py: the cluster job failed: {p.stderr[-2000:]}")
    store = Store(home)
    man = Manifest.model_validate(store.manifest(p.stdout.strip().splitlines()[-1]))
    return man.generation.wall_seconds, man


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num-demos", type=int, default=40)
    ap.add_argument("--full-demos", type=int, default=100, help="0 skips the full-size run")
    ap.add_argument("--planner", default="greedy")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--full-home", default=None, help="publish the full-size dataset here (default: a temp folder)")
    ap.add_argument("--task", default="iiwa_bimanual")
    ap.add_argument("--cluster", action="store_true", help="also run on a two-node loopback Ray cluster")
    args = ap.parse_args()

    root = Path(tempfile.mkdtemp(prefix="cf-bench-"))
    ensure_ray(root, num_cpus=2)
    out: dict = {"planner": args.planner, "task": args.task, "num_demos": args.num_demos, "seed": args.seed}
    load(out, "start")
    files = {}
    runs = [("1", 1), ("2", 2)] + ([("2 on the loopback cluster", 2)] if args.cluster else [])
    for name, workers in runs:
        spec = JobSpec(task=args.task, planner=args.planner, num_demos=args.num_demos, seed=args.seed, workers=workers)
        key = name.split()[0] + ("_cluster" if "cluster" in name else "")
        if "cluster" in name:
            wall, man = cluster_job(args, root / "cluster", root / "cluster-ray")
        else:
            wall, man, _ = timed_job(spec, root / f"w{workers}")
        files[key] = man.files
        dpm = 60.0 * man.num_demos / wall
        out[f"accepted_per_minute_{key}"] = round(dpm, 2)
        out[f"attempts_per_minute_{key}"] = round(60.0 * man.num_demos_attempted / wall, 2)
        out[f"wall_s_{key}"] = round(wall, 1)
        print(
            f"{name} worker(s): {man.num_demos} demos ({man.num_demos_attempted} attempted) in "
            f"{wall:.1f} s = {dpm:.1f} accepted demos/min",
            flush=True,
        )
    one = out["accepted_per_minute_1"]
    out["efficiency_2"] = round(out["accepted_per_minute_2"] / (2 * one), 3)
    out["identical"] = len({json.dumps(f, sort_keys=True) for f in files.values()}) == 1
    print(f"parallel efficiency, 2 workers: {100 * out['efficiency_2']:.0f} %", end="")
    if args.cluster:
        out["efficiency_2_cluster"] = round(out["accepted_per_minute_2_cluster"] / (2 * one), 3)
        print(f"; on the two-node cluster: {100 * out['efficiency_2_cluster']:.0f} %", end="")
    print(f"; published data identical: {out['identical']}")
    if args.full_demos:
        spec = JobSpec(task=args.task, planner=args.planner, num_demos=args.full_demos, seed=args.seed, workers=2)
        wall, man, _ = timed_job(spec, Path(args.full_home) if args.full_home else root / "full")
        out["full_demos"] = args.full_demos
        out["full_wall_s"] = round(wall, 1)
        out["full_attempted"] = man.num_demos_attempted
        print(
            f"{args.full_demos} {args.planner} demos with 2 workers: {wall:.1f} s "
            f"({wall / 60:.1f} min, {man.num_demos_attempted} attempted), published as {man.version}"
        )
    print(f"(data left in {root})")
    load(out, "end")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
