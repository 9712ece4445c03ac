"""Execution drift: how far MuJoCo's object ends from the planned one when a greedy plan's contact
segments are replayed open-loop from their planned start states.

    python bench/fidelity.py [--seeds 12] [--first-seed 0] [--workers 2]
                             [--table-friction F] [--v-contact V] [--execution open-loop|closed-loop]

For each seed a greedy plan is made; each of its contact segments is executed alone (reset to the
planned grasp state, commands on the rollout's timeline, no transit after it). Reported per
horizon the object's position error (m) and yaw error (rad) against the plan: after 1 and after 15
planner steps (executed and planned poses at the same time), and at the end of the segment (after
the last command has been held for SETTLE_STEPS steps, against the planned final pose); over whole
segments, the ratio of executed to planned yaw change. The flags change one execution parameter at a time for A/B runs. Last line: one JSON
object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
os.environ.setdefault("OMP_NUM_THREADS", "1")

HORIZONS = (1, 15)
SETTLE_STEPS = 5  # planner steps (min_step each) that the last command is held before the end is judged


def _one(args):
    seed, table_friction, v_contact, execution, damping, impratio, solref, rot_damping = args
    from factory.contact import ContactModel
    from factory.planning.greedy import greedy_search
    from factory.planning.plan import CONTACT
    from factory.sim.demo import start_state
    from factory.sim.mujoco_model import build_mujoco_world
    from factory.sim.rollout import Chunk, RolloutConfig, execute_segment, knot_samples
    from factory.tasks import get_task

    task = get_task("iiwa_bimanual")
    cm = ContactModel(task.scene)
    scene = task.scene
    if table_friction is not None:
        scene = replace(scene, table=replace(scene.table, friction=table_friction))
    if rot_damping is not None:
        scene = replace(scene, obj=replace(scene.obj, rotational_damping=rot_damping))
    if solref is not None:
        scene = replace(scene, sim=replace(scene.sim, solref=(solref, 1.0)))
    if impratio is not None:
        scene = replace(scene, sim=replace(scene.sim, impratio=impratio))
    if damping is not None:
        scene = replace(scene, obj=replace(scene.obj, damping=damping))
    world = build_mujoco_world(scene)
    cfg = RolloutConfig(execution=execution)
    if v_contact is not None:
        cfg = replace(cfg, v_contact=v_contact)
    rng = np.random.default_rng(seed)
    plan = greedy_search(cm, task, start_state(cm, task, rng), rng)
    rows = []
    for seg in plan.segments:
        if seg.kind != CONTACT:
            continue
        ep = execute_segment(world, seg, task.data_dt, cfg, task, SETTLE_STEPS, cm)
        idx = knot_samples(Chunk(seg, None), task.data_dt, cfg, world.n_obj_q)
        row = {"steps": seg.num_steps}
        for k in HORIZONS:  # executed against planned at the same time (the plan interpolated)
            if k <= seg.num_steps:
                i = min(idx[k], len(ep) - 1)
                d = ep.object_pose[i] - ep.plan_object_pose[i]
                row[f"step{k}_pos_err"] = float(np.hypot(d[0], d[1]))
                row[f"step{k}_yaw_err"] = float(abs(d[2]))
        d = ep.object_pose[-1] - seg.q[-1][:3]
        row["segment_pos_err"] = float(np.hypot(d[0], d[1]))
        row["segment_yaw_err"] = float(abs(d[2]))
        planned = seg.q[-1][2] - seg.q[0][2]
        executed = ep.object_pose[-1][2] - seg.q[0][2]
        row["planned_yaw"] = float(planned)
        row["yaw_ratio"] = float(executed / planned) if abs(planned) > 0.05 else None
        rows.append(row)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=12)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--table-friction", type=float, default=None, help="override the table's friction")
    p.add_argument("--v-contact", type=float, default=None, help="override the contact joint speed (rad/s)")
    p.add_argument("--object-damping", type=float, default=None, help="override the object's damping")
    p.add_argument("--impratio", type=float, default=None, help="override MuJoCo's impratio")
    p.add_argument("--solref", type=float, default=None, help="override MuJoCo's contact time constant (s)")
    p.add_argument("--rotational-damping", type=float, default=None, help="override the object's rotational damping")
    p.add_argument("--execution", choices=("open-loop", "closed-loop"), default="open-loop")
    a = p.parse_args(argv)
    jobs = [
        (s, a.table_friction, a.v_contact, a.execution, a.object_damping, a.impratio, a.solref, a.rotational_damping)
        for s in range(a.first_seed, a.first_seed + a.seeds)
    ]
    with ProcessPoolExecutor(a.workers) as ex:
        rows = [r for rs in ex.map(_one, jobs) for r in rs]

    def med(key, long_only=False):
        vals = [r[key] for r in rows if key in r and r[key] is not None and (not long_only or r["steps"] >= 15)]
        return float(np.median(vals)) if vals else None

    out = {
        "seeds": a.seeds,
        "first_seed": a.first_seed,
        "execution": a.execution,
        "table_friction": a.table_friction,
        "v_contact": a.v_contact,
        "object_damping": a.object_damping,
        "impratio": a.impratio,
        "solref": a.solref,
        "rotational_damping": a.rotational_damping,
        "segments": len(rows),
        "median_segment_steps": med("steps"),
    }
    for key in ["step1", "step15", "segment"]:
        out[f"{key}_pos_err_median"] = med(f"{key}_pos_err")
        out[f"{key}_yaw_err_median"] = med(f"{key}_yaw_err")
    out["step_pos_err_median"] = out["step1_pos_err_median"]
    out["segment_yaw_ratio_median"] = med("yaw_ratio")
    ratios = [r["yaw_ratio"] for r in rows if r["yaw_ratio"] is not None]
    out["segment_yaw_ratio_quartiles"] = [float(x) for x in np.percentile(ratios, [25, 75])] if ratios else None
    for k, v in out.items():
        print(f"{k}: {v}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
