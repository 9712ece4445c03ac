"""Learning curve: closed-loop success of a run's step checkpoints, drawn as a PNG.

    python bench/learning_curve.py --run greedy=RUN_DIR --run rrt=RUN_DIR [--episodes 50] [--seed 0]
        [--png learning_curve.png] [--threads N] [--time-limit 300]

Each RUN_DIR holds the `step-NNNNNNN.pt` checkpoints a `trainer --snapshots ...` run kept. Every
checkpoint is evaluated on the same `--episodes` start states (`trainer eval`'s loop and metrics);
results are cached in RUN_DIR/curve.json by checkpoint hash, evaluation settings and success rule, so adding a
checkpoint or a run re-evaluates only what is new. Last line: one JSON object.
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
    args = ap.parse_args()
    runs = {}
    for r in args.run:
        label, sep, path = r.partition("=")
        if not sep or not Path(path).is_dir():
            ap.error(f"--run must be LABEL=RUN_DIR with an existing folder, got {r!r}")
        if not list(Path(path).glob("step-*.pt")):
            ap.error(f"--run {r}: no step-*.pt checkpoints (train with --snapshots)")
        runs[label] = Path(path)
    if args.episodes < 1:
        ap.error("--episodes must be at least 1")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    curves = {label: evaluate_run(path, args.episodes, args.seed, args.time_limit) for label, path in runs.items()}
    draw(curves, Path(args.png), args.episodes)
    for label, recs in curves.items():
        print(label + ": " + ", ".join(f"{r['step']} steps {r['success_rate']:.0%}" for r in recs))
    print(json.dumps({"png": args.png, "episodes": args.episodes, "seed": args.seed, "curves": curves}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
