"""The argument parser every command-line tool here uses."""

from __future__ import annotations

import argparse


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit status 2, the same in every tool."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def add_eval_args(p: Parser) -> None:
    """The closed-loop evaluation options `trainer eval` and `policy-client` share."""
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--time-limit",
        type=float,
        default=None,
        help="seconds per episode (default: the task's, 300 for IiwaBimanual, 120 for AllegroHand)",
    )
    p.add_argument(
        "--execute",
        type=int,
        default=None,
        help="actions executed per chunk before replanning (default: the policy's execute horizon)",
    )
    p.add_argument(
        "--warm-start",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="denoise each chunk from the rest of the previous one (default: the policy's, where its chunks overlap)",
    )
    p.add_argument(
        "--ensemble",
        type=float,
        default=None,
        help="temporal ensembling: blend each new chunk's first actions with the unexecuted rest of "
        "the previous chunk, weight W on the old falling linearly to 0 across the overlap (W in [0, 1); "
        "needs --execute below h_a; default: the policy's, 0 is off)",
    )
    p.add_argument(
        "--switch-tolerance",
        type=float,
        default=None,
        help="hybrid policy: rad from the canonical orientation nearest the goal at which the main policy hands over (default 0.3)",
    )
    p.add_argument(
        "--settle-time", type=float, default=None, help="hybrid policy: s the cube must stay there (default 0.5)"
    )
    p.add_argument(
        "--open-time", type=float, default=None, help="hybrid policy: s to open the hand before adjusting (default 1.0)"
    )
    p.add_argument("--json", action="store_true", help="last line: one JSON object of the metrics")


def eval_task_or_exit(p: Parser, args, policy_task: str) -> str:
    """The task to evaluate on: --task if it shares the policy's scene and pose layout, else exit 2."""
    from factory.tasks import TASKS, get_task

    if args.task is None:
        return policy_task
    if args.task not in TASKS:
        p.error(f"--task: unknown task {args.task!r}; known tasks: {', '.join(TASKS.names())}")
    mine, other = get_task(policy_task), get_task(args.task)
    if other.scene.name != mine.scene.name or other.pose_size != mine.pose_size:
        p.error(f"--task {args.task}: the policy was trained on {policy_task}, a task of another robot or pose layout")
    return args.task


def hybrid_or_exit(p: Parser, args, pair: bool, task: str):
    """The HybridConfig of a policy pair (None without one); exit 2 on hybrid options without a
    pair, or a pair on a task whose cube has no canonical orientations."""
    from factory.sim.evaluation import BadEvalConfig, HybridConfig
    from factory.tasks import get_task

    given = {
        k: v
        for k, v in (
            ("tolerance", args.switch_tolerance),
            ("settle_time", args.settle_time),
            ("open_time", args.open_time),
        )
        if v is not None
    }
    if not pair:
        if given:
            flag = {"tolerance": "--switch-tolerance", "settle_time": "--settle-time", "open_time": "--open-time"}
            p.error(f"{flag[next(iter(given))]} is for a hybrid policy pair (an adjustment policy)")
        return None
    if get_task(task).pose_size != 7:
        p.error(f"a hybrid policy switches at a cube's canonical orientations: task {task} has a planar object")
    try:
        return HybridConfig(**given)
    except BadEvalConfig as e:
        p.error(str(e))


def check_eval_args(
    p: Parser,
    args,
    h_a: int | None = None,
    execute_default: int | None = None,
    ensemble_default: float = 0.0,
    warm_default: bool = False,
):
    """Exit 2 on bad evaluation options; with the policy's h_a known, return its EvalConfig.
    Without --ensemble or --warm-start the policy's own settings are used (its preset's,
    `ensemble_default` and `warm_default`), where its chunks overlap."""
    if args.episodes < 1:
        p.error("--episodes must be at least 1")
    if args.seed < 0:
        p.error("--seed must be non-negative")
    if args.time_limit is not None and not 0 < args.time_limit <= 3600:
        p.error("--time-limit must be in (0, 3600] seconds")
    if args.ensemble is not None and not 0 <= args.ensemble < 1:
        p.error(f"--ensemble must be in [0, 1), got {args.ensemble}")
    if h_a is None:
        return None
    from factory.sim.evaluation import BadEvalConfig, EvalConfig, check_rollout

    if args.execute is not None and not 1 <= args.execute <= h_a:
        p.error(f"--execute must be in [1, {h_a}] (the policy's h_a)")
    overlap = (args.execute or execute_default or h_a) < h_a
    ensemble = args.ensemble if args.ensemble is not None else ensemble_default if overlap else 0.0
    warm = args.warm_start if args.warm_start is not None else warm_default and overlap
    rc = EvalConfig(args.time_limit, args.execute, warm, ensemble=ensemble)
    try:
        check_rollout(rc, h_a, execute_default or h_a)
    except BadEvalConfig as e:
        flag = "--warm-start" if args.warm_start else "--ensemble" if args.ensemble else None
        p.error(f"{flag}: {e}" if flag else str(e))
    return rc
