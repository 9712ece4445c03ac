"""The `factory` command line."""

from __future__ import annotations

import argparse
import json
import os
import sys

# Offscreen rendering on a headless machine: choose EGL before anything imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")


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


def _cmd_plan(args) -> int:
    from factory.demo import make_demo
    from factory.render import plot_top_view, write_frames, write_video
    from factory.tasks import get_task

    task = get_task(args.task)
    demo = make_demo(task, args.planner, args.seed)
    s = demo.summary(task)
    if not args.json:
        print(f"{task.name}, planner {s['planner']}, seed {s['seed']}")
        print(f"  plan:     reached goal {s['plan_success']}, position error {s['plan_position_error']:.3f} m, "
              f"orientation error {s['plan_orientation_error']:.3f} rad")
        print(f"  executed: success {s['success']}, position error {s['position_error']:.3f} m, "
              f"orientation error {s['orientation_error']:.3f} rad"
              + ("" if s["accepted"] else f"  REJECTED: {s['reject_reason']}"))
        print(f"  {s['num_segments']} contact segments, {s['num_regrasps']} regrasps, {s['num_steps']} recorded "
              f"steps in {s['num_episodes']} chunks; planning {s['plan_seconds']:.2f} s, rollout "
              f"{s['rollout_seconds']:.2f} s")
    if args.video:
        n = write_video(task, demo.rollout, args.video)
        print(f"  video: {args.video} ({n} frames)", file=sys.stderr if args.json else sys.stdout)
    if args.frames:
        n = write_frames(task, demo.rollout, args.frames)
        print(f"  frames: {args.frames} ({n} PNG files)", file=sys.stderr if args.json else sys.stdout)
    if args.plot:
        plot_top_view(task, demo.rollout, args.plot, f"{task.name}, {args.planner}, seed {args.seed}")
        print(f"  plot: {args.plot}", file=sys.stderr if args.json else sys.stdout)
    print(json.dumps(s))
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit status 2), as the rest of the tools print them."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    from factory.tasks import TASKS

    from factory.demo import PLANNERS

    p = _Parser(prog="factory", description="contact-factory: planner-made demonstrations")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    push = sub.add_parser("push", help="run a scripted push in the planning model and MuJoCo side by side")
    push.add_argument("--task", choices=TASKS, default="iiwa_bimanual")
    push.add_argument("--seed", type=int, default=0)
    push.add_argument("--steps", type=int, default=15)
    push.add_argument("--json", action="store_true", help="print only the JSON summary")
    push.set_defaults(func=_cmd_push)

    plan = sub.add_parser("plan", help="plan one demo and execute it in MuJoCo")
    plan.add_argument("--task", choices=TASKS, default="iiwa_bimanual")
    plan.add_argument("--planner", choices=PLANNERS, default="greedy")
    plan.add_argument("--seed", type=int, default=0)
    plan.add_argument("--json", action="store_true", help="print only the JSON summary")
    plan.add_argument("--video", metavar="PATH.mp4", help="render the executed demo offscreen to an MP4")
    plan.add_argument("--frames", metavar="DIR", help="render the executed demo as PNG frames")
    plan.add_argument("--plot", metavar="PATH.png", help="top view of the object path, planned vs executed")
    plan.set_defaults(func=_cmd_plan)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
