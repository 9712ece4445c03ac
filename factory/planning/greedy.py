"""Greedy Search (the paper's Algorithm 2): grasp, push toward the final goal until stuck, regrasp.

No subgoals are sampled: every PlanContact step aims at the goal itself, which is what makes the
demonstrations consistent. A contact segment ends when PlanContact finds no improving command
(at a joint limit or not), at the goal, or when progress stalls; then the arms regrasp. Of a few
sampled grasps, the one whose push gets furthest is used: most grasps cannot turn the cylinder
far, and one that can ends its segment at the arms' joint limits, as the paper describes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from factory.contact import ContactModel
from factory.errors import BadConfig, require_positive
from factory.planning.grasp import GraspConfig
from factory.planning.plan import CONTACT, TRANSIT, Plan, Segment
from factory.planning.plan_contact import PlanContactConfig, object_error, padded_limits, plan_contact
from factory.planning.regrasp import regrasp_of
from factory.planning.transit import TransitConfig
from factory.tasks import Task


@dataclass(frozen=True)
class GreedyConfig:
    """Budgets and tolerances of Greedy Search."""

    max_grasps: int = 120  # grasp samples in all, including useless ones
    grasp_candidates: int = 6  # grasps sampled, and pushed, per regrasp; the furthest push is kept
    max_segments: int = 40
    max_segment_steps: int = 400  # a safety cap only: segments end when PlanContact gives up
    limit_tolerance: float = 0.02  # rad: a joint this close to its padded limit counts as at it
    stall_window: int = 6  # steps over which the error must drop by at least stall_progress
    stall_progress: float = 5e-3
    backtrack_after: int = 3  # transit failures in a row before the last push is undone
    max_backtracks: int = 5
    max_approach_steps: int = 4  # consecutive steps that only bring the arms back to the object
    goal_fraction: float = 0.25  # plan until errors are below this fraction of the success thresholds
    contact: PlanContactConfig = field(default_factory=PlanContactConfig)
    grasp: GraspConfig = field(default_factory=GraspConfig)
    transit: TransitConfig = field(default_factory=TransitConfig)

    def __post_init__(self):
        require_positive(
            self,
            "max_grasps",
            "grasp_candidates",
            "max_segments",
            "max_segment_steps",
            "stall_window",
            "goal_fraction",
            "max_approach_steps",
        )
        if self.limit_tolerance < 0 or self.stall_progress < 0 or self.backtrack_after < 1 or self.max_backtracks < 0:
            raise BadConfig(
                "GreedyConfig: limit_tolerance, stall_progress and max_backtracks must be "
                "non-negative, backtrack_after at least 1"
            )


def reached(task: Task, q_obj: np.ndarray, fraction: float) -> bool:
    """Whether an object pose is within `fraction` of the task's success thresholds."""
    dp, dr = task.pose_errors(q_obj)
    return dp < fraction * task.success_position and dr < fraction * task.success_orientation


# Why a contact segment ended (counted per plan in `Plan.info["segment_ends"]`).
END_GOAL = "goal"  # the object is within goal_fraction of the success thresholds
END_JOINT_LIMIT = "joint_limit"  # no improving command, with a padded joint limit active
END_NO_IMPROVEMENT = "no_improvement"  # no improving command, no joint limit in the way
END_STALL = "stall"  # commands still improve, but by less than stall_progress over stall_window
END_LOST_CONTACT = "lost_contact"  # the arms only chase an object that slid off them
END_SAFETY_CAP = "safety_cap"  # max_segment_steps reached (far above typical lengths)
SEGMENT_ENDS = (END_GOAL, END_JOINT_LIMIT, END_NO_IMPROVEMENT, END_STALL, END_LOST_CONTACT, END_SAFETY_CAP)


def push_segment(
    cm: ContactModel, task: Task, q: np.ndarray, goal: np.ndarray, cfg: GreedyConfig
) -> tuple[Segment | None, str]:
    """Iterate PlanContact toward `goal` from grasp q until it gives up; the segment (None if not one
    step moved the object) and why it ended (one of SEGMENT_ENDS).

    A joint that reaches its padded limit stays there (the QP's bounds) while the others keep
    pushing: the segment ends when no command improves, and that end counts as a joint limit if
    one was active then, which is the paper's "push until a joint limit".
    """
    qs: list[np.ndarray] = [q]
    us: list[np.ndarray] = []
    errs: list[float] = []
    n_o = cm.pm.n_obj_q
    approaching = 0
    why = END_SAFETY_CAP
    for _ in range(cfg.max_segment_steps):
        u_bar = us[-1] if us else q[n_o:]
        step = plan_contact(cm, task, qs[-1], goal, u_bar, cfg.contact)
        if step is None:
            why = END_JOINT_LIMIT if _at_padded_limit(cm, qs[-1], u_bar, cfg) else END_NO_IMPROVEMENT
            break
        approaching = approaching + 1 if step.approach else 0
        if approaching > cfg.max_approach_steps:
            why = END_LOST_CONTACT
            break
        qs.append(step.q_next)
        us.append(step.u)
        errs.append(step.error)
        if reached(task, step.q_next[:n_o], cfg.goal_fraction):
            why = END_GOAL
            break
        w = cfg.stall_window
        if len(errs) > w and errs[-w - 1] - errs[-1] < cfg.stall_progress:
            why = END_STALL
            break
    while us and np.allclose(qs[-1][:n_o], qs[-2][:n_o], atol=1e-9, rtol=0):
        qs.pop()  # trailing steps that never moved the object carry nothing for the data
        us.pop()
    if not us:
        return None, why
    return Segment(CONTACT, np.array(qs), np.array(us)), why


def _at_padded_limit(cm: ContactModel, q: np.ndarray, u: np.ndarray, cfg: GreedyConfig) -> bool:
    """Whether the command or the joints sit at (or beyond) a padded joint limit."""
    lo, hi = padded_limits(cm, cfg.contact.limit_padding)
    r = q[cm.pm.n_obj_q :]
    tol = cfg.limit_tolerance
    return bool(np.any((u <= lo + tol) | (u >= hi - tol) | (r <= lo + tol) | (r >= hi - tol)))


def transit_segment(q: np.ndarray, waypoints: list[np.ndarray], n_o: int) -> Segment:
    """A transit: release the squeeze (command = current joints), then the waypoints in turn."""
    robot = [q[n_o:]] + list(waypoints[1:])
    qs = np.array([np.concatenate([q[:n_o], r]) for r in [q[n_o:]] + robot])
    return Segment(TRANSIT, qs, np.array(robot))


def greedy_search(
    cm: ContactModel, task: Task, q0: np.ndarray, rng: np.random.Generator, cfg: GreedyConfig = GreedyConfig()
) -> Plan:
    """Plan from q0 (object pose + robot joints) to the task's goal."""
    n_o = cm.pm.n_obj_q
    rg = regrasp_of(task)
    q = np.asarray(q0, float)
    segments: list[Segment] = []
    grasps = calls = 0
    why = {"no_grasp": 0, "no_push": 0, "no_transit": 0, "backtracks": 0}
    stuck = 0  # consecutive grasps that no transit reaches
    ends: list[str] = []  # why each kept contact segment ended, in plan order
    while grasps < cfg.max_grasps and sum(s.kind == CONTACT for s in segments) < cfg.max_segments:
        if reached(task, q[:n_o], cfg.goal_fraction):
            break
        # Sample a few grasps, push from each as far as PlanContact goes and keep the one that
        # brings the object closest to the goal (still greedy: every push aims at the goal).
        err_now = object_error(cm, task, cfg.contact, q[:n_o], task.goal)
        candidates: list = []
        for _ in range(cfg.grasp_candidates):
            if grasps >= cfg.max_grasps:
                break
            grasps += 1
            grasp = rg.sample(cm, task, q, rng, cfg)
            if grasp is None:
                why["no_grasp"] += 1
                continue
            push, end = push_segment(cm, task, np.concatenate([grasp.object_pose(q[:n_o]), grasp.q]), task.goal, cfg)
            calls += 0 if push is None else push.num_steps + 1
            if push is None:
                why["no_push"] += 1
                continue  # a grasp that cannot move the object toward the goal is not used
            gain = err_now - object_error(cm, task, cfg.contact, push.q[-1][:n_o], task.goal)
            candidates.append((gain, len(candidates), grasp, push, end))
        if not candidates:
            continue
        chosen = None
        for _, _, grasp, push, end in sorted(candidates, key=lambda c: (-c[0], c[1])):
            path = rg.transit(cm, task, grasp.object_pose(q[:n_o]), q[n_o:], grasp, rng, cfg)
            if path is not None:
                chosen = path, push, end
                break
            why["no_transit"] += 1
        if chosen is None:
            stuck += 1
            if stuck >= cfg.backtrack_after and segments and why["backtracks"] < cfg.max_backtracks:
                # The last push left the arms where no transit gets out (an arm wrapped round
                # the object): undo it and push again from the state before, with a new grasp.
                segments = segments[:-2]
                ends = ends[:-1]
                q = segments[-1].q[-1] if segments else np.asarray(q0, float)
                why["backtracks"] += 1
                stuck = 0
            continue
        path, push, end = chosen
        stuck = 0
        released = np.concatenate([push.q[0][:n_o], q[n_o:]])  # (the object as it settles, if it does)
        segments += [transit_segment(released, path, n_o), push]
        ends.append(end)
        q = push.q[-1]
    return Plan(
        "greedy",
        np.asarray(q0, float),
        tuple(segments),
        reached(task, q[:n_o], cfg.goal_fraction),
        calls,
        {"grasps_sampled": grasps, "grasps_unused": why, "segment_ends": ends},
    )
