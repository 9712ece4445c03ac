"""A whole plan run once in MuJoCo without resets, planned again from the simulator's state at
each primitive boundary (the roadmap's `Plan.info["boundaries"]`) and after its final adjustment.

Chained primitives compound each one's MuJoCo error: the plan's next primitive was planned from
where the planning model left the cube, not from where MuJoCo did. Here the executor runs the
plan up to the end of its first primitive, reads the executed state, and asks the planner for a
new plan from there (the same goal, the demo's generator drawn on); a plan with no primitive left
runs whole (its final adjustment) and is followed by another if the goal is still unmet; it stops
when the goal is met, a plan is empty, or `max_rounds` plans were made.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from factory.contact import ContactModel
from factory.planning.plan import Plan
from factory.sim.mujoco_model import MujocoWorld
from factory.sim.rollout import NoResetOutcome, RolloutConfig, chunk_plan, execute_chunks_without_resets
from factory.tasks import Task


@dataclass(frozen=True)
class ReplanRound:
    """One plan's run in `execute_replanning`: what it ran and where MuJoCo left the cube."""

    ran: str  # the plan's first primitive (run up to its end), or "whole" (a plan with none left)
    stage: str  # the plan's Plan.info["stage"] (where the planner says it stopped)
    reject: str | None  # the plan's Plan.info["reject"]: a plan that is no demo (its connection did not arrive)
    planned: np.ndarray  # the object's planned pose at the end of what ran
    executed: np.ndarray  # MuJoCo's object pose there


def execute_replanning(
    task: Task,
    world: MujocoWorld,
    plan: Plan,
    replan: Callable[[np.ndarray], Plan],
    cfg: RolloutConfig = RolloutConfig(),
    cm: ContactModel | None = None,
    regrasp: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    max_rounds: int = 8,
    rounds_out: list[ReplanRound] | None = None,
) -> tuple[NoResetOutcome, int]:
    """Run `plan` from its start without resets, planning again with `replan(executed state)` at
    each primitive boundary; the outcome over the whole run (as execute_without_resets reports
    it) and how many plans were made in all. `rounds_out`: a list that receives each plan's
    ReplanRound, for a look at where such runs fail (bench/roadmap.py reports them)."""
    n_o = world.n_obj_q
    q0 = np.asarray(plan.q0, float)
    reset, rounds = True, 1
    parts: list[NoResetOutcome] = []
    while True:
        cut = plan.info.get("boundaries") or []
        last = rounds >= max_rounds
        segments = plan.segments if last or not cut else plan.segments[: cut[0]]
        out = execute_chunks_without_resets(
            task, world, chunk_plan(replace(plan, segments=segments)), q0, cfg, cm, regrasp, reset
        )
        parts.append(out)
        if rounds_out is not None:
            made = plan.info.get("made") or []
            rounds_out.append(
                ReplanRound(
                    made[0] if cut and not last and made else "whole",
                    str(plan.info.get("stage", "")),
                    plan.info.get("reject"),
                    np.array(segments[-1].q[-1][:n_o] if segments else q0[:n_o], float),
                    np.array(out.final_state[:n_o], float),
                )
            )
        # A plan run whole (its final adjustment) that left the goal unmet is planned again too:
        # MuJoCo's pushes fall short of the planned ones by a few hundredths of a radian each.
        if last or out.reached_goal or not out.accepted or not segments:
            break
        state = out.final_state
        # The next run starts where MuJoCo is, with the last command still in force.
        q0 = np.concatenate([state[:n_o], _last_command(segments, state[n_o:])])
        reset = False
        plan = replan(np.asarray(state, float))
        rounds += 1
    return _joined(task, parts, cfg), rounds


def _last_command(segments, fallback: np.ndarray) -> np.ndarray:
    for s in reversed(segments):
        if len(s.u):
            return np.asarray(s.u[-1], float)
    return fallback


def _joined(task: Task, parts: list[NoResetOutcome], cfg: RolloutConfig) -> NoResetOutcome:
    end = parts[-1]
    tilt = max(p.max_tilt for p in parts)
    return replace(
        end,
        chunk_starts=tuple(s for p in parts for s in p.chunk_starts),
        within_bounds=all(p.within_bounds for p in parts),
        max_tilt=tilt,
        upright=not task.upright or tilt <= cfg.max_tilt,
        divergences=sum(p.divergences for p in parts),
        num_samples=sum(p.num_samples for p in parts),
        bridged_chunks=sum(p.bridged_chunks for p in parts),
    )
