"""Roadmap benchmark (AllegroHand): each primitive of the library from perturbed MuJoCo starts,
then one roadmap demo per seed of a task and data split.

    python bench/roadmap.py [--task allegro_hand_easy] [--split main] [--seeds 10] [--first-seed 900]
                            [--primitive-starts 20] [--workers 2] [--skip-primitives]

`--seeds 0` checks the primitives only.

The library is the one `factory roadmap build` makes (built here if missing; $FACTORY_HOME or
$FACTORY_ROADMAP_DIR say where). Reported per demo and summarised: whether the plan meets the
goal (3 cm, 0.4 rad), whether the chunked execution does (chunks reset to their planned starts),
whether the whole plan executed once without resets does (make_demo's no_reset, as a job records
it), the plan time and where a failing plan stopped (the start connection, which primitive, or the
final adjustment). For the runs without resets, each plan's round (factory.sim.replan.ReplanRound):
what it ran, how far MuJoCo's cube ended from the plan's, where it lay on the palm; summarised as
how often each primitive missed in MuJoCo (more than 1 cm or 0.2 rad from its planned end) and
how the failing runs ended. The last line is one JSON object.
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


def _primitives(task_name: str, starts: int) -> dict:
    from factory.contact import ContactModel
    from factory.planning.plan import Plan
    from factory.planning.roadmap_library import load_library, start_pose
    from factory.sim.demo import planner_config
    from factory.sim.mujoco_model import build_mujoco_world
    from factory.sim.primitives import validate
    from factory.tasks import get_task

    task = get_task(task_name)
    cfg = planner_config(task, "roadmap")
    lib = load_library(task, cfg.library, cfg.library_sha256)
    assert lib is not None
    cm, world = ContactModel(task.scene), build_mujoco_world(task.scene)
    out = {}
    for (kind, start), prim in sorted(lib.primitives.items()):
        p0 = start_pose(task, start, cfg.library)
        segs = prim.anchored(p0)
        plan = Plan("roadmap-primitive", segs[0].q[0].copy(), segs, True, 0)
        out[f"{kind}/{start}"] = validate(task, plan, cfg.library, world, cm, starts, 99)
    return {"library": lib.sha256, "primitives": out}


def _one(args):
    task_name, split, seed = args
    from dataclasses import replace

    from factory import se3
    from factory.contact import ContactModel
    from factory.sim.demo import make_demo
    from factory.sim.mujoco_model import build_mujoco_world
    from factory.tasks import get_task

    task = get_task(task_name)
    cm, world = ContactModel(task.scene), build_mujoco_world(task.scene)
    d = make_demo(task, "roadmap", seed, cm, world, split=split, no_reset=True)
    t = replace(task, goal=d.goal)
    nr = d.no_reset  # None: the plan is no demo (its start never connected)
    info = d.plan.info
    plan_ok = bool(t.is_success(d.plan.final_q[:7]))
    stopped = "none" if plan_ok else info["stage"]
    if stopped == "primitive":  # which one: the last that did not end where it should
        stopped = f"primitive {info.get('failed', '?')}"
    elif stopped == "goal":  # the planner's own test (half the thresholds) passed, the task's did not
        stopped = "final adjustment"
    s = d.summary(task)
    rounds = []
    for r in d.no_reset_rounds:
        dp, dr = se3.pose_errors(r.executed, r.planned)
        rounds.append(
            {
                "ran": r.ran,
                "reject": r.reject,
                "miss": bool(dp > MISS[0] or dr > MISS[1]),
                "mujoco_vs_plan": [round(dp, 4), round(dr, 3)],
                "at": [round(float(x), 4) for x in r.executed[:2] - task.init_pose[:2]],
            }
        )
    return {
        "seed": seed,
        "path": info["path"],
        "wrist_start": info.get("wrist_start"),
        "leaned": bool(info.get("leaned", False)),
        "primitives_made": info["made"],
        "replans": info["replans"],
        "plan_success": plan_ok,
        "stopped_at": stopped,
        "plan_seconds": round(d.plan_seconds, 2),
        "rollout_seconds": round(d.rollout_seconds, 2),
        "chunked_success": bool(s["success"]),
        "accepted": bool(s["accepted"]),
        "no_reset_success": bool(nr is not None and nr.success),
        "no_reset_errors": None if nr is None else [round(nr.position_error, 4), round(nr.orientation_error, 3)],
        "no_reset_plans": d.no_reset_plans,
        "no_reset_ended": _ended(nr, rounds),
        "rounds": rounds,
    }


# m, rad between MuJoCo's cube and the plan's at the end of a round: a primitive that missed (the
# library's own check, factory.sim.primitives.validate)
MISS = (0.01, 0.2)


def _ended(nr, rounds: list[dict]) -> str:
    """How a run without resets ended: "goal", or why not."""
    if nr is None:
        return "start never connected"
    if nr.success:
        return "goal"
    if not nr.accepted:
        return "not accepted (bounds, tilt or divergence)"
    if rounds and rounds[-1]["reject"]:
        return "the last plan made again did not connect"
    if len(rounds) >= 8:
        return "out of plans"
    return "short of the goal"


def _misses(rows: list[dict]) -> dict[str, list[int]]:
    """Per primitive a round ran: [rounds that missed in MuJoCo, rounds run] (refused plans left out)."""
    out: dict[str, list[int]] = {}
    for r in rows:
        for x in r["rounds"]:
            if not x["reject"]:
                counts = out.setdefault(x["ran"], [0, 0])
                counts[0] += int(x["miss"])
                counts[1] += 1
    return dict(sorted(out.items()))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="allegro_hand_easy")
    p.add_argument("--split", default="main", help="main, adjustment, adjustment-uniform, or none")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--first-seed", type=int, default=900)
    p.add_argument("--primitive-starts", type=int, default=20)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--skip-primitives", action="store_true")
    a = p.parse_args()
    split = None if a.split == "none" else a.split
    report: dict = {"task": a.task, "split": split}
    load(report, "start")
    if not a.skip_primitives:
        t0 = time.perf_counter()
        report.update(_primitives(a.task, a.primitive_starts))
        print(f"primitives from {a.primitive_starts} perturbed MuJoCo starts ({time.perf_counter() - t0:.0f} s):")
        for k, v in report["primitives"].items():
            print(f"  {k:16s} {v:.0%} end within 1 cm and 0.2 rad of the plan")
    seeds = range(a.first_seed, a.first_seed + a.seeds)
    if not seeds:  # --seeds 0: the primitives only
        load(report, "end")
        print(json.dumps(report))
        return
    with ProcessPoolExecutor(a.workers) as ex:
        rows = list(ex.map(_one, [(a.task, split, s) for s in seeds]))
    for r in rows:
        print(json.dumps(r))
    n = len(rows)
    report.update(
        {
            "seeds": [a.first_seed, a.first_seed + a.seeds - 1],
            "plan_success_rate": sum(r["plan_success"] for r in rows) / n,
            "chunked_success_rate": sum(r["chunked_success"] for r in rows) / n,
            "no_reset_success_rate": sum(r["no_reset_success"] for r in rows) / n,
            "median_plan_seconds": float(np.median([r["plan_seconds"] for r in rows])),
            "median_rollout_seconds": float(np.median([r["rollout_seconds"] for r in rows])),
            "stopped_at": dict(Counter(r["stopped_at"] for r in rows if r["stopped_at"] != "none")),
            "no_reset_ended": dict(Counter(r["no_reset_ended"] for r in rows)),
            "mujoco_misses": _misses(rows),
        }
    )
    print("runs without resets, how they ended:", report["no_reset_ended"])
    print("rounds that missed in MuJoCo / rounds run, by what they ran:", report["mujoco_misses"])
    load(report, "end")
    print(json.dumps(report))


if __name__ == "__main__":
    main()
