"""The data-scaling row (the paper's Table III): planners x dataset sizes, one training budget,
the same evaluation episodes.

    python bench/scaling.py --source greedy=HOME:v1 --source rrt=HOME2:v1 --sizes 100,500 \
        --out DIR [--preset cpu] [--epochs 20] [--seed 0] [--threads 1] [--parallel 2] \
        [--episodes 100] [--eval-seed 2960 --eval-seed 2961] [--time-limit S] [--snapshots 2000,4000]

Each `--source` names one published version per planner, as large as the largest size it is to
fill. A size below the version's demo count is its lowest-attempt part (`factory datasets derive
--keep-lowest attempt:F`), which is exactly what a job of the same seed and that size publishes, so
every size of a planner is one job's data and the sizes are nested. Each cell is trained with
`trainer` (same preset, epochs, seed and threads) into DIR/<planner>-<size>, and its `latest.pt`
evaluated with `trainer eval --json` on every `--eval-seed`: the same start states for every cell.

Every step is skipped when its output is there (a derive is idempotent; a finished run is not
trained again and an unfinished one is resumed; an evaluation's JSON is kept), so the script can be
stopped and run again. Last line: one JSON object with every cell.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NoReturn

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent


@dataclass(frozen=True)
class Source:
    planner: str  # the row's label
    home: str
    version: str


@dataclass(frozen=True)
class Cell:
    planner: str
    size: int
    home: str
    version: str  # the version holding exactly `size` demos
    run: str


def fail(message: str, status: int = 2) -> NoReturn:
    """One line on stderr and the exit status: 2 for what the command line asked, 1 for a step
    that failed."""
    print(f"scaling.py: {message}", file=sys.stderr)
    raise SystemExit(status)


def parse_source(text: str) -> Source:
    label, sep, rest = text.partition("=")
    home, sep2, version = rest.rpartition(":")
    if not (sep and sep2 and label and home and version):
        fail(f"--source {text!r}: expected LABEL=HOME:VERSION")
    return Source(label, home, version)


def run(cmd: list[str], log: Path | None = None) -> str:
    """`cmd`'s stdout; its stderr goes to `log` (or is shown); a failure stops the script."""
    err = log.open("a") if log else None
    try:
        out = subprocess.run(cmd, cwd=ROOT, check=False, text=True, stdout=subprocess.PIPE, stderr=err)
    finally:
        if err:
            err.close()
    if out.returncode != 0:
        fail(f"{' '.join(cmd)} exited {out.returncode}" + (f" (see {log})" if log else ""), 1)
    return out.stdout


def num_demos(home: str, version: str) -> int:
    show = json.loads(run([str(BIN / "factory"), "datasets", "show", version, "--home", home, "--json"]))
    return int(show["num_demos"])


def cell_version(src: Source, size: int, out: Path) -> str:
    """The version of `src` with its first `size` demos by attempt (the source itself at its size)."""
    n = num_demos(src.home, src.version)
    if size > n:
        fail(f"{src.planner} {src.home}:{src.version} has {n} demos, fewer than {size}")
    if size == n:
        return src.version
    fraction = size / n
    derived = json.loads(
        run(
            [
                str(BIN / "factory"),
                "datasets",
                "derive",
                src.version,
                "--keep-lowest",
                f"attempt:{fraction!r}",
                "--name",
                f"{src.planner}-{size}",
                "--home",
                src.home,
                "--json",
            ],
            out / "derive.log",
        )
    )
    got = num_demos(src.home, derived["version"])
    if got != size:
        fail(f"deriving {size} of {n} demos gave {got}")
    return str(derived["version"])


def finished(cell: Cell, a: argparse.Namespace) -> bool:
    """Whether the cell's run folder holds its finished run; another run there stops the script
    (an unfinished one of the same settings is resumed, and `trainer --resume` checks the rest)."""
    import torch

    path = Path(cell.run) / "latest.pt"
    if not path.exists():
        return False
    ck = torch.load(path, weights_only=True, map_location="cpu")
    cfg, meta = ck["config"], ck["meta"]
    want = {"dataset_version": cell.version, "preset": a.preset, "epochs": a.epochs, "seed": a.seed}
    have = {"dataset_version": meta.get("dataset_version"), **{k: cfg.get(k) for k in ("preset", "epochs", "seed")}}
    if have != want:
        fail(f"{cell.run} holds another run ({have}, not {want}): give another --out")
    return int(ck["epoch"]) >= a.epochs


def train(cell: Cell, a: argparse.Namespace) -> None:
    run_dir = Path(cell.run)
    if finished(cell, a):
        return
    cmd = [
        str(BIN / "trainer"),
        "--dataset",
        cell.version,
        "--home",
        cell.home,
        "--preset",
        a.preset,
        "--epochs",
        str(a.epochs),
        "--seed",
        str(a.seed),
        "--threads",
        str(a.threads),
        "--out",
        cell.run,
    ]
    if a.snapshots:
        cmd += ["--snapshots", a.snapshots]
    if (run_dir / "latest.pt").exists():
        cmd.append("--resume")
    run_dir.mkdir(parents=True, exist_ok=True)
    run(cmd, run_dir / "train.log")


def evaluate(cell: Cell, eval_seed: int, a: argparse.Namespace) -> dict:
    limit = "" if a.time_limit is None else f"-{a.time_limit:g}s"
    path = Path(cell.run) / f"eval-{eval_seed}-{a.episodes}{limit}.json"
    if not path.exists():
        text = run(
            [
                str(BIN / "trainer"),
                "eval",
                "--checkpoint",
                str(Path(cell.run) / "latest.pt"),
                "--episodes",
                str(a.episodes),
                "--seed",
                str(eval_seed),
                "--threads",
                str(a.threads),
                "--json",
                *([] if a.time_limit is None else ["--time-limit", str(a.time_limit)]),
            ],
            Path(cell.run) / "eval.log",
        )
        metrics = json.loads(text.strip().splitlines()[-1])
        path.write_text(json.dumps(metrics, indent=1) + "\n")
    return json.loads(path.read_text())


def cell_result(cell: Cell, a: argparse.Namespace) -> dict:
    train(cell, a)
    evals = {}
    for s in a.eval_seed:
        m = evaluate(cell, s, a)
        evals[str(s)] = {
            k: m.get(k)
            for k in (
                "success_rate",
                "left_bounds",
                "timeouts",
                "timeouts_partly_turned",
                "yaw_sign_changes_mean",
                "success_duration_s_mean",
            )
        }
    return {**asdict(cell), "evals": evals}


def table(results: list[dict], planners: list[str], sizes: list[int], seeds: list[int]) -> str:
    by = {(r["planner"], r["size"]): r for r in results}
    head = "| demos | " + " | ".join(planners) + (" | gap |" if len(planners) == 2 else " |")
    rows = [head, "|" + "---|" * (len(planners) + 1 + (len(planners) == 2))]
    for size in sizes:
        rates: list[float | None] = []
        cells = []
        for p in planners:
            r = by.get((p, size))
            if r is None:
                cells.append("–")
                rates.append(None)
                continue
            per = [r["evals"][str(s)]["success_rate"] for s in seeds]
            cells.append(" / ".join(f"{100 * x:.0f} %" for x in per))
            rates.append(sum(per) / len(per))
        gap = ""
        if len(planners) == 2:
            a, b = rates
            gap = f" {100 * (a - b):+.0f} |" if a is not None and b is not None else " – |"
        rows.append(f"| {size} | " + " | ".join(cells) + " |" + gap)
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", action="append", required=True, help="LABEL=HOME:VERSION, one per planner")
    ap.add_argument("--sizes", default="100,500", help="comma-separated dataset sizes")
    ap.add_argument("--out", required=True, help="folder for the runs and evaluations")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--parallel", type=int, default=1, help="cells trained and evaluated at once")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--eval-seed", type=int, action="append", help="repeatable (default 2960)")
    ap.add_argument("--time-limit", type=float, help="episode time limit, s (default: the task's)")
    ap.add_argument("--snapshots", default="", help="passed to trainer --snapshots")
    a = ap.parse_args(argv)
    a.eval_seed = a.eval_seed or [2960]
    sources = [parse_source(s) for s in a.source]
    try:
        sizes = sorted({int(x) for x in a.sizes.split(",")})
    except ValueError:
        fail(f"--sizes {a.sizes!r}: expected comma-separated integers")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cells = []
    for src in sources:
        for size in sizes:
            if size > num_demos(src.home, src.version):
                print(f"{src.planner}-{size}: skipped, {src.home}:{src.version} is smaller", flush=True)
                continue
            version = cell_version(src, size, out)
            cells.append(Cell(src.planner, size, src.home, version, str(out / f"{src.planner}-{size}")))
    with ThreadPoolExecutor(max_workers=max(1, a.parallel)) as pool:
        results = list(pool.map(lambda c: cell_result(c, a), cells))
    for r in results:
        print(f"{r['planner']}-{r['size']} ({r['home']}:{r['version']}): {json.dumps(r['evals'])}", flush=True)
    print(table(results, [s.planner for s in sources], sizes, a.eval_seed))
    budget = {"preset": a.preset, "epochs": a.epochs, "seed": a.seed, "threads": a.threads}
    evaluation = {"episodes": a.episodes, "eval_seeds": a.eval_seed, "time_limit": a.time_limit}
    print(json.dumps({"budget": budget, "evaluation": evaluation, "cells": results}))


if __name__ == "__main__":
    main()
