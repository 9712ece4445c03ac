"""The `factory` command line."""

from __future__ import annotations

import argparse
import json
import sys


def _cmd_push(args) -> int:
    from factory.push import run_push
    from factory.tasks import get_task

    if args.steps < 1:
        print("factory push: error: --steps must be at least 1", file=sys.stderr)
        return 2
    task = get_task(args.task)
    r = run_push(task, seed=args.seed, steps=args.steps)
    if not args.json:
        x, y, yaw = r.start_pose
        print(f"IiwaBimanual push, seed {r.seed}: cylinder starts at x={x:.3f} m, y={y:.3f} m, yaw={yaw:.3f} rad;")
        print(f"the right arm's first joint sweeps {r.steps} steps of the planner (h = 0.05 s) into it.")
        for name, d, wall in (("planning model (quasi-dynamic, exact QP)", r.plan_displacement, r.plan_wall_s),
                              ("MuJoCo (second-order, unsmoothed)", r.mujoco_displacement, r.mujoco_wall_s)):
            print(f"  {name:42s} dx={d[0]:+.4f} m  dy={d[1]:+.4f} m  dyaw={d[2]:+.4f} rad   ({wall * 1e3:.0f} ms)")
        print(f"  agreement: direction cosine {r.direction_cosine:.3f}, MuJoCo/plan distance ratio {r.distance_ratio:.2f}, "
              f"max MuJoCo penetration {r.mujoco_max_penetration * 1e3:.2f} mm")
    print(json.dumps(r.to_dict()))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from factory.tasks import TASKS

    p = argparse.ArgumentParser(prog="factory", description="contact-factory: planner-made demonstrations")
    sub = p.add_subparsers(dest="command", required=True)
    push = sub.add_parser("push", help="run a scripted push in the planning model and MuJoCo side by side")
    push.add_argument("--task", choices=TASKS, default="iiwa_bimanual")
    push.add_argument("--seed", type=int, default=0)
    push.add_argument("--steps", type=int, default=15)
    push.add_argument("--json", action="store_true", help="print only the JSON summary")
    push.set_defaults(func=_cmd_push)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
