"""The latency of one action chunk at batch 1 against the number of strided denoising steps, for
a task's network (its horizons, pose layout and joint count), one thread by default.

    python bench/inference.py [--task allegro_hand_easy] [--preset cpu] [--steps 20,10,7,5]
        [--repeats 15] [--threads 1]

The network is untrained (latency does not depend on the weights) and built as the trainer builds
it for that task's data (`with_task_horizons`, `build_model`). The inputs are random tensors of the
network's normalised sizes, so this times `DDPM.sample` alone: what `Policy.act` adds is a few
array conversions. Step counts are timed in turns (round-robin) so a change in the machine's load
falls on all of them; each figure is a median. `trainer eval --inference-steps N` and
`policy-server --inference-steps N` run a trained policy that way. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from factory.tasks import TASKS, get_task  # noqa: E402
from trainer.config import preset, with_task_horizons  # noqa: E402
from trainer.model import DDPM  # noqa: E402
from trainer.policy import build_model  # noqa: E402
from trainer.pose_features import for_pose_dim  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="allegro_hand_easy", choices=TASKS.names())
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--steps", default="20,10,7,5", help="comma-separated strided denoising steps")
    ap.add_argument("--repeats", type=int, default=15, help="timed chunks per step count")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    try:
        steps = [int(s) for s in a.steps.split(",")]
    except ValueError:
        ap.error(f"--steps {a.steps!r}: expected comma-separated integers")
    torch.set_num_threads(a.threads)
    task = get_task(a.task)
    features = for_pose_dim(task.pose_size)
    cfg = with_task_horizons(preset(a.preset), features.name == "planar", task.obs_horizon, task.action_horizon)
    if not all(1 <= s <= cfg.train_steps for s in steps):
        ap.error(f"--steps must each be in [1, {cfg.train_steps}] (the preset's train_steps)")
    action_dim = task.scene.n_robot
    state_dim = task.pose_size + action_dim
    torch.manual_seed(0)
    model = build_model(cfg, state_dim, action_dim, features).eval()
    net_state = state_dim - features.pose_dim + features.feature_dim
    obs = torch.rand(1, cfg.obs_horizon, net_state) * 2 - 1
    goal = torch.rand(1, features.goal_dim) * 2 - 1
    ddpm = DDPM(cfg.train_steps)
    shape = (1, cfg.action_horizon, action_dim)
    times: dict[int, list[float]] = {s: [] for s in steps}
    with torch.no_grad():
        for s in steps:  # warm-up
            ddpm.sample(model, shape, obs, goal, s, torch.Generator().manual_seed(0))
        for r in range(a.repeats):
            for s in steps:
                t = time.perf_counter()
                ddpm.sample(model, shape, obs, goal, s, torch.Generator().manual_seed(r))
                times[s].append((time.perf_counter() - t) * 1e3)
    ms = {s: float(np.median(times[s])) for s in steps}
    params = sum(p.numel() for p in model.parameters())
    print(
        f"{a.task}, preset {cfg.preset} (h_o {cfg.obs_horizon}, h_a {cfg.action_horizon}, {features.name} poses), "
        f"{params / 1e6:.2f} M parameters, {torch.get_num_threads()} thread(s); trained with {cfg.inference_steps} steps"
    )
    for s in steps:
        print(f"  {s:3d} steps: {ms[s]:7.1f} ms per chunk at batch 1")
    out = {
        "task": a.task,
        "preset": cfg.preset,
        "obs_horizon": cfg.obs_horizon,
        "action_horizon": cfg.action_horizon,
        "pose_features": features.name,
        "params": params,
        "threads": torch.get_num_threads(),
        "trained_inference_steps": cfg.inference_steps,
        "chunk_ms_batch1": {str(s): round(ms[s], 2) for s in steps},
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
