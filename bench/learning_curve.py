"""Learning curve: closed-loop success of a run's step checkpoints, drawn as a PNG.

    python bench/learning_curve.py --run greedy=RUN_DIR --run rrt=RUN_DIR [--episodes 50] [--seed 0]
        [--png learning_curve.png] [--threads N] [--time-limit 300]
        [--extend-to STEPS --every N --home HOME]

Each RUN_DIR holds the `step-NNNNNNN.pt` checkpoints a `trainer --snapshots ...` run kept. Every
checkpoint is evaluated on the same `--episodes` start states (`trainer eval`'s loop and metrics);
results are cached in RUN_DIR/curve.json by checkpoint hash, evaluation settings and success rule, so adding a
checkpoint or a run re-evaluates only what is new. Last line: one JSON object.

`--extend-to STEPS` first trains each run on to STEPS steps from its latest.pt, keeping a
checkpoint every `--every` steps, so a finished curve is extended, not started again. Only a run
with the constant learning-rate schedule can be (trainer/resume.py): its checkpoint at step N is
what an N-step run ends with; a cosine run's rate depends on its length, and it is refused.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
os.environ.setdefault("MUJOCO_GL", "egl")


def evaluate_run(run: Path, episodes: int, seed: int, time_limit: float) -> list[dict]:
    """One record per step checkpoint of `run`, oldest first (cached in run/curve.json)."""
    import hashlib

    from factory.data.store import sha256_file
    from factory.fsio import atomic_write_json
    from factory.sim.evaluation import SUCCESS_RULE, EvalConfig
    from trainer.evaluate import evaluate
    from trainer.policy import load_policy

    cache_path = run / "curve.json"
    cache = json.loads(cache_path.read_text()) if cache_path.exists() else {}
    out = []
    for ck in sorted(run.glob("step-*.pt")):
        rule = hashlib.sha256(SUCCESS_RULE.encode()).hexdigest()[:8]
        key = f"{sha256_file(ck)}:{episodes}:{seed}:{time_limit}:{rule}"
        if key not in cache:
            policy = load_policy(ck)
            m = evaluate(policy, episodes, seed, EvalConfig(time_limit)).metrics()
            cache[key] = {
                "checkpoint": ck.name,
                "step": int(ck.stem.split("-")[1]),
                "samples": int(ck.stem.split("-")[1]) * policy.cfg.batch_size,
                "planner": policy.meta.get("planner"),
                "dataset_version": policy.meta.get("dataset_version"),
                **{
                    k: m[k]
                    for k in (
                        "episodes",
                        "success_rate",
                        "orientation_error_mean",
                        "position_error_mean",
                        "timeouts",
                        "yaw_sign_changes_mean",
                    )
                },
            }
            atomic_write_json(cache_path, cache, sort_keys=False)
        out.append(cache[key])
    return sorted(out, key=lambda r: r["step"])


def extend_run(run: Path, home: str | None, steps: int, every: int) -> int:
    """Train `run` on from its latest.pt to at least `steps` steps (whole epochs), keeping
    step-NNNNNNN.pt every `every` steps; returns the steps reached. SystemExit(2) with one line
    when the run cannot be extended."""
    from dataclasses import replace

    import torch

    from factory.data.provenance import code_version
    from factory.data.store import open_store
    from trainer.config import TrainConfig
    from trainer.errors import TrainerError
    from trainer.mix import DataMix
    from trainer.train import Trainer

    latest = run / "latest.pt"
    if not latest.exists():
        raise SystemExit(f"learning_curve: error: --extend-to: no latest.pt in {run}")
    ck = torch.load(latest, map_location="cpu", weights_only=True, mmap=True)
    cfg = TrainConfig.from_dict(ck["config"])
    if cfg.lr_schedule != "constant":
        print(
            f"learning_curve: error: --extend-to: {run} was trained with the {cfg.lr_schedule} schedule, whose rate "
            "depends on the run's length; only a constant-schedule run can be extended",
            file=sys.stderr,
        )
        raise SystemExit(2)
    meta = ck["meta"]
    done, per_epoch = int(ck["step"]), int(ck["step"]) // max(1, ck["epoch"])
    del ck
    parts = meta.get("datasets") or [{"version": meta["dataset_version"], "weight": None}]
    weights = [p["weight"] for p in parts]
    mix = DataMix(tuple(p["version"] for p in parts), None if None in weights else tuple(weights))
    if steps <= done:
        return done
    epochs = -(-steps // per_epoch)
    snaps = tuple(range(every, epochs * per_epoch + 1, every))
    try:
        tr = Trainer(
            open_store(home),
            mix,
            replace(cfg, epochs=epochs),
            run,
            {"code_version": code_version()},
            snapshot_steps=snaps,
            bf16=bool(meta.get("bf16", False)),  # the run's arithmetic (on the CPU: slow, but the same run)
        )
        tr.load(latest)
    except TrainerError as e:
        print(f"learning_curve: error: --extend-to: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    with open(run / "train_log.jsonl", "a") as log:
        tr.run(log=log)
    return tr.step


def draw(curves: dict[str, list[dict]], png: Path, episodes: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for label, recs in curves.items():
        ax.plot([r["step"] for r in recs], [100 * r["success_rate"] for r in recs], marker="o", label=label)
    ax.set_xlabel("training steps")
    ax.set_ylabel(f"closed-loop success, % of {episodes} episodes")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", required=True, help="LABEL=RUN_DIR (repeatable)")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-limit", type=float, default=300.0)
    ap.add_argument("--png", default="learning_curve.png")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--extend-to", type=int, default=None, help="train each run on to this many steps first")
    ap.add_argument("--every", type=int, default=None, help="with --extend-to: steps between kept checkpoints")
    ap.add_argument("--home", default=None, help="with --extend-to: the runs' dataset home")
    args = ap.parse_args()
    if args.extend_to is not None and (args.extend_to < 1 or not args.every or args.every < 1):
        ap.error("--extend-to needs a positive step count and --every N (N >= 1)")
    runs = {}
    for r in args.run:
        label, sep, path = r.partition("=")
        if not sep or not Path(path).is_dir():
            ap.error(f"--run must be LABEL=RUN_DIR with an existing folder, got {r!r}")
        if args.extend_to is None and not list(Path(path).glob("step-*.pt")):
            ap.error(f"--run {r}: no step-*.pt checkpoints (train with --snapshots)")
        runs[label] = Path(path)
    if args.episodes < 1:
        ap.error("--episodes must be at least 1")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    if args.extend_to is not None:
        for label, path in runs.items():
            print(
                f"{label}: trained to {extend_run(path, args.home, args.extend_to, args.every)} steps", file=sys.stderr
            )
    curves = {label: evaluate_run(path, args.episodes, args.seed, args.time_limit) for label, path in runs.items()}
    draw(curves, Path(args.png), args.episodes)
    for label, recs in curves.items():
        print(label + ": " + ", ".join(f"{r['step']} steps {r['success_rate']:.0%}" for r in recs))
    print(json.dumps({"png": args.png, "episodes": args.episodes, "seed": args.seed, "curves": curves}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
