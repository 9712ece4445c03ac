"""Greedy Search (the paper's Algorithm 2): grasp, push toward the final goal until stuck, regrasp.

No subgoals are sampled: every PlanContact step aims at the goal itself, which is what makes the
demonstrations consistent. A contact segment ends at the goal, at an active padded joint limit,
when PlanContact finds no improving command, or when progress stalls; then the arms regrasp.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from factory.contact import ContactModel
from factory.planning.grasp import GraspConfig, sample_grasp
from factory.planning.plan import CONTACT, TRANSIT, Plan, Segment
from factory.planning.plan_contact import PlanContactConfig, plan_contact
from factory.planning.transit import TransitConfig, plan_transit
from factory.tasks import Task


@dataclass(frozen=True)
class GreedyConfig:
    """Budgets and tolerances of Greedy Search."""

    max_grasps: int = 60  # grasp samples in all, including useless ones
    max_segments: int = 40
    max_segment_steps: int = 15
    stall_window: int = 6  # steps over which the error must drop by at least stall_progress
    stall_progress: float = 5e-3
    backtrack_after: int = 3  # transit failures in a row before the last push is undone
    max_backtracks: int = 5
    max_approach_steps: int = 4  # consecutive steps that only bring the arms back to the object
    goal_fraction: float = 0.25  # plan until errors are below this fraction of the success thresholds
    contact: PlanContactConfig = field(default_factory=PlanContactConfig)
    grasp: GraspConfig = field(default_factory=GraspConfig)
    transit: TransitConfig = field(default_factory=TransitConfig)


def reached(task: Task, q_obj: np.ndarray, fraction: float) -> bool:
    """Whether an object pose is within `fraction` of the task's success thresholds."""
    dp, dr = task.pose_errors(q_obj)
    return dp < fraction * task.success_position and dr < fraction * task.success_orientation


def push_segment(cm: ContactModel, task: Task, q: np.ndarray, goal: np.ndarray,
                 cfg: GreedyConfig) -> Segment | None:
    """Iterate PlanContact toward `goal` from grasp q; None if not one step improves."""
    qs, us, errs = [q], [], []
    n_o = cm.pm.n_obj_q
    approaching = 0
    for _ in range(cfg.max_segment_steps):
        step = plan_contact(cm, task, qs[-1], goal, us[-1] if us else q[n_o:], cfg.contact)
        if step is None:
            break
        approaching = approaching + 1 if step.approach else 0
        if approaching > cfg.max_approach_steps:
            break
        qs.append(step.q_next)
        us.append(step.u)
        errs.append(step.error)
        if step.at_joint_limit or reached(task, step.q_next[:n_o], cfg.goal_fraction):
            break
        w = cfg.stall_window
        if len(errs) > w and errs[-w - 1] - errs[-1] < cfg.stall_progress:
            break
    while us and np.allclose(qs[-1][:n_o], qs[-2][:n_o], atol=1e-9, rtol=0):
        qs.pop()  # trailing steps that never moved the object carry nothing for the data
        us.pop()
    if not us:
        return None
    return Segment(CONTACT, np.array(qs), np.array(us))


def transit_segment(q: np.ndarray, waypoints: list[np.ndarray], n_o: int) -> Segment:
    """A transit: release the squeeze (command = current joints), then the waypoints in turn."""
    robot = [q[n_o:]] + list(waypoints[1:])
    qs = np.array([np.concatenate([q[:n_o], r]) for r in [q[n_o:]] + robot])
    return Segment(TRANSIT, qs, np.array(robot))


def greedy_search(cm: ContactModel, task: Task, q0: np.ndarray, rng: np.random.Generator,
                  cfg: GreedyConfig = GreedyConfig()) -> Plan:
    """Plan from q0 (object pose + robot joints) to the task's goal."""
    n_o = cm.pm.n_obj_q
    q = np.asarray(q0, float)
    segments: list[Segment] = []
    grasps = calls = 0
    why = {"no_grasp": 0, "no_push": 0, "no_transit": 0, "backtracks": 0}
    stuck = 0  # consecutive grasps that no transit reaches
    while grasps < cfg.max_grasps and sum(s.kind == CONTACT for s in segments) < cfg.max_segments:
        if reached(task, q[:n_o], cfg.goal_fraction):
            break
        grasps += 1
        grasp = sample_grasp(cm, task, q[:n_o], rng, cfg.grasp)
        if grasp is None:
            why["no_grasp"] += 1
            continue
        push = push_segment(cm, task, np.concatenate([q[:n_o], grasp.q]), task.goal, cfg)
        calls += 0 if push is None else push.num_steps + 1
        if push is None:
            why["no_push"] += 1
            continue  # a grasp that cannot move the object toward the goal is not used
        path = plan_transit(cm, task, q[:n_o], q[n_o:], grasp, rng, cfg.transit)
        if path is None:
            why["no_transit"] += 1
            stuck += 1
            if stuck >= cfg.backtrack_after and segments and why["backtracks"] < cfg.max_backtracks:
                # The last push left the arms where no transit gets out (an arm wrapped round
                # the object): undo it and push again from the state before, with a new grasp.
                segments = segments[:-2]
                q = segments[-1].q[-1] if segments else np.asarray(q0, float)
                why["backtracks"] += 1
                stuck = 0
            continue
        stuck = 0
        segments += [transit_segment(q, path, n_o), push]
        q = push.q[-1]
    return Plan("greedy", np.asarray(q0, float), tuple(segments), reached(task, q[:n_o], cfg.goal_fraction),
                calls, {"grasps_sampled": grasps, "grasps_unused": why})
