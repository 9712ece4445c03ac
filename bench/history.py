"""The same generation job on earlier commits: did a change make it slower?

    python bench/history.py COMMIT [COMMIT ...] [--num-demos 24] [--seed 39391] [--workers 2]
                            [--planner greedy] [--task iiwa_bimanual] [--homes DIR]

Each commit is checked out into a temporary git worktree and runs `factory generate` with this
environment's packages (PYTHONPATH points at the worktree, so its code is the one imported) into
a fresh home. The whole command's wall time is measured, Ray's start and the publish included,
as a user pays them. The seeds a job gives its demos changed once (53-bit demo seeds), so two
commits on either side of that change run different demos of the same job: compare the per
attempt rate, and read it beside the seed spread that `bench/generation_profile.py --jobs` reports.

The load average at the start and end of each run is printed: a figure from a busy machine is
not a regression. Last line: one JSON object keyed by commit.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.jobs import generate_command  # noqa: E402

PUBLISHED = re.compile(r"published (\S+): (\d+) demos \((\d+) attempted")


def run_commit(commit: str, args, tmp: Path) -> dict:
    tree = tmp / f"tree-{commit}"
    subprocess.run(
        ["git", "-C", str(ROOT), "worktree", "add", "--detach", "-f", str(tree), commit],
        check=True,
        capture_output=True,
    )
    try:
        home = Path(args.homes) / commit if args.homes else tmp / f"home-{commit}"
        env = dict(os.environ, PYTHONPATH=str(tree), FACTORY_HOME=str(home), OMP_NUM_THREADS="1")
        cmd = generate_command(args.task, args.planner, args.num_demos, args.seed, args.workers)
        load0 = os.getloadavg()[0]
        t = time.perf_counter()
        p = subprocess.run(cmd, env=env, cwd=tree, capture_output=True, text=True)
        wall = time.perf_counter() - t
        load1 = os.getloadavg()[0]
        m = PUBLISHED.search(p.stdout + p.stderr)
        if p.returncode != 0 or m is None:
            return {"error": (p.stdout + p.stderr)[-400:], "wall_s": round(wall, 1)}
        demos, attempts = int(m.group(2)), int(m.group(3))
        return {
            "wall_s": round(wall, 1),
            "demos": demos,
            "attempted": attempts,
            "accepted_per_min": round(60 * demos / wall, 1),
            "attempts_per_min": round(60 * attempts / wall, 1),
            "load_start": round(load0, 2),
            "load_end": round(load1, 2),
        }
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], capture_output=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("commits", nargs="+")
    ap.add_argument("--num-demos", type=int, default=24)
    ap.add_argument("--seed", type=int, default=39391)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--planner", default="greedy")
    ap.add_argument("--task", default="iiwa_bimanual")
    ap.add_argument("--homes", default=None, help="keep each commit's dataset in HOMES/<commit> (to compare them)")
    args = ap.parse_args()
    out = {}
    with tempfile.TemporaryDirectory(prefix="cf-history-") as tmp:
        for c in args.commits:
            sha = subprocess.run(
                ["git", "-C", str(ROOT), "rev-parse", "--short", c], check=True, capture_output=True, text=True
            ).stdout.strip()
            r = run_commit(sha, args, Path(tmp))
            out[sha] = r
            print(sha, r, flush=True)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
