"""Planner benchmark: plan + execute one demo per seed for each planner and print the figures.

    python bench/planners.py [--task iiwa_bimanual] [--seeds 50] [--first-seed 0] [--planners greedy,rrt]
                             [--workers 2] [--rrt-nodes N] [--execution open-loop|closed-loop] [--skip-no-reset]

`--planners` defaults to the task's planners and `--rrt-nodes` to the task's Contact-RRT budget
(6000 on IiwaBimanual, 10000 on AllegroHand-Yaw).

Each demo runs in one process (one core); `--workers` only runs several seeds side by side. The
last line is one JSON object keyed by planner.

Every plan is also executed once with no reset between its chunks (`execute_without_resets`, same
execution mode), as a policy faces it: `no_reset_success_rate` is the fraction of those executions
that meet the goal and would be accepted, next to `success_rate` (chunks reset to their planned
starts). `--skip-no-reset` leaves it out (it adds about one rollout's time per demo).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from bench.machine import load  # noqa: E402

os.environ.setdefault("OMP_NUM_THREADS", "1")


def _one(args):
    task_name, planner, seed, rrt_nodes, execution, no_reset = args
    from dataclasses import replace

    from factory.contact import ContactModel
    from factory.planning.plan import CONTACT
    from factory.sim.demo import make_demo, planner_config
    from factory.sim.mujoco_model import build_mujoco_world
    from factory.sim.rollout import RolloutConfig, execute_without_resets
    from factory.tasks import get_task

    task = get_task(task_name)
    cfg = planner_config(task, planner)
    if planner == "rrt" and rrt_nodes:
        cfg = replace(cfg, max_nodes=rrt_nodes)
    rollout_cfg = RolloutConfig(execution=execution)
    t0 = time.perf_counter()  # the models' construction counted, as when make_demo built them
    cm, world = ContactModel(task.scene), build_mujoco_world(task.scene)
    d = make_demo(task, planner, seed, cm=cm, world=world, planner_cfg=cfg, rollout_cfg=rollout_cfg)
    wall = time.perf_counter() - t0
    s = d.summary(task)
    # Progress per contact segment with the paper's weighted distance D (planned states).
    prog = [
        task.progress_distance(seg.q[0][: task.pose_size]) - task.progress_distance(seg.q[-1][: task.pose_size])
        for seg in d.plan.segments
        if seg.kind == CONTACT
    ]
    s.update(
        wall_seconds=wall,
        segment_progress=prog,
        segment_ends=d.plan.info.get("segment_ends", []),
        demo_seconds=sum(len(e) for e in d.rollout.episodes) * task.data_dt,
    )
    if no_reset:
        # The whole plan once, chained, from its start state: no chunk reset to its planned start.
        t1 = time.perf_counter()
        nr = execute_without_resets(replace(task, goal=d.goal), world, d.plan, rollout_cfg, cm)
        s.update(
            no_reset_success=bool(nr.success),
            no_reset_reached=bool(nr.reached_goal),
            no_reset_accepted=bool(nr.accepted),
            no_reset_position_error=float(nr.position_error),
            no_reset_orientation_error=float(nr.orientation_error),
            no_reset_divergences=nr.divergences,
            no_reset_seconds=time.perf_counter() - t1,
        )
    return s


def _no_reset_figures(rows) -> dict:
    """Per planner: how the plans fare executed once with no reset between chunks."""
    if not rows or "no_reset_success" not in rows[0]:
        return {}
    return {
        "no_reset_success_rate": float(np.mean([r["no_reset_success"] for r in rows])),
        "no_reset_reached_rate": float(np.mean([r["no_reset_reached"] for r in rows])),
        "no_reset_accepted_rate": float(np.mean([r["no_reset_accepted"] for r in rows])),
        "no_reset_median_position_error": float(np.median([r["no_reset_position_error"] for r in rows])),
        "no_reset_median_orientation_error": float(np.median([r["no_reset_orientation_error"] for r in rows])),
        "no_reset_median_seconds": float(np.median([r["no_reset_seconds"] for r in rows])),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=50)
    p.add_argument("--first-seed", type=int, default=0, help="seeds are first-seed .. first-seed + seeds - 1")
    p.add_argument("--task", default="iiwa_bimanual")
    p.add_argument("--planners", default=None, help="comma-separated (default: the task's planners)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--execution", choices=("open-loop", "closed-loop"), default="closed-loop")
    p.add_argument("--rrt-nodes", type=int, default=None, help="Contact-RRT node budget (default: the task's)")
    p.add_argument(
        "--skip-no-reset",
        action="store_true",
        help="do not also execute each plan once with no reset between chunks",
    )
    a = p.parse_args(argv)
    from factory.tasks import TASKS

    planners = a.planners.split(",") if a.planners else list(TASKS.get(a.task).planners)
    out: dict = {}
    machine: dict = {}
    load(machine, "start")
    for planner in planners:
        jobs = [
            (a.task, planner, s, a.rrt_nodes, a.execution, not a.skip_no_reset)
            for s in range(a.first_seed, a.first_seed + a.seeds)
        ]
        with ProcessPoolExecutor(a.workers) as ex:
            rows = list(ex.map(_one, jobs))
        for r in rows:
            no_reset = (
                f"no-reset success {r['no_reset_success']!s:5} pos {r['no_reset_position_error']:.3f} m "
                f"ori {r['no_reset_orientation_error']:.3f} rad "
                if "no_reset_success" in r
                else ""
            )
            print(
                f"{planner} seed {r['seed']:3d}: plan {r['plan_success']!s:5} exec success {r['success']!s:5} "
                f"accepted {r['accepted']!s:5} pos {r['position_error']:.3f} m ori {r['orientation_error']:.3f} rad "
                f"{no_reset}segments {r['num_segments']:2d} wall {r['wall_seconds']:.1f} s {r['reject_reason']}",
                flush=True,
            )
        prog = np.concatenate([r["segment_progress"] for r in rows if r["segment_progress"]] or [np.zeros(0)])
        ends = Counter(e for r in rows for e in r["segment_ends"])
        out[planner] = {
            "seeds": a.seeds,
            "first_seed": a.first_seed,
            "execution": a.execution,
            "rrt_nodes": a.rrt_nodes if planner == "rrt" else None,
            "plan_success_rate": float(np.mean([r["plan_success"] for r in rows])),
            "success_rate": float(np.mean([r["success"] for r in rows])),
            "accepted_rate": float(np.mean([r["accepted"] for r in rows])),
            "median_seconds": float(np.median([r["wall_seconds"] for r in rows])),
            "median_plan_seconds": float(np.median([r["plan_seconds"] for r in rows])),
            "median_segments": float(np.median([r["num_segments"] for r in rows])),
            "negative_progress_fraction": float(np.mean(prog < 0)) if len(prog) else 0.0,
            "segments_total": int(len(prog)),
            "median_demo_seconds": float(np.median([r["demo_seconds"] for r in rows])),
            # Why contact segments ended (greedy; Contact-RRT segments end where its path regrasps).
            "segment_ends": dict(sorted(ends.items())),
            **_no_reset_figures(rows),
        }
        print(json.dumps({planner: out[planner]}), flush=True)
    _print_table(out)
    load(machine, "end")
    print(json.dumps({**out, **machine}))
    return 0


def _print_table(out: dict) -> None:
    """One row per planner: the chunked (reset) figures beside the no-reset ones."""
    print(
        f"{'planner':8} {'plan ok':>8} {'exec ok':>8} {'accepted':>8} {'no-reset ok':>11} "
        f"{'no-reset pos':>12} {'no-reset ori':>12}"
    )
    for planner, f in out.items():
        nr = (
            f"{f['no_reset_success_rate']:11.0%} {f['no_reset_median_position_error']:10.4f} m "
            f"{f['no_reset_median_orientation_error']:8.3f} rad"
            if "no_reset_success_rate" in f
            else f"{'skipped':>11}"
        )
        print(
            f"{planner:8} {f['plan_success_rate']:8.0%} {f['success_rate']:8.0%} {f['accepted_rate']:8.0%} {nr}",
            flush=True,
        )


if __name__ == "__main__":
    sys.exit(main())
