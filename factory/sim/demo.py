"""One demonstration end to end: seeded start state, plan (any registered planner), chunked rollout."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace

import numpy as np

from factory.contact import ContactModel
from factory.errors import FactoryError
from factory.planning.collision import min_clearance
from factory.planning.plan import Plan
from factory.planning.registry import PLANNERS, task_settings
from factory.sim.mujoco_model import MujocoWorld, build_mujoco_world
from factory.sim.primitives import prepare_roadmap
from factory.sim.replan import ReplanRound, execute_replanning
from factory.sim.rollout import NoResetOutcome, Rollout, RolloutConfig, execute_without_resets, rollout_plan
from factory.tasks import Task
from factory.tasks.base import Split

START_SPREAD = 0.5  # rad: start joints are drawn within this of the park pose


# Planners whose settings name something built outside the code: settings -> the settings a job
# records, with it resolved (the roadmap's library: built in MuJoCo if missing, its sha256 filled in).
PREPARE = {"roadmap": prepare_roadmap}


def planner_config(task: Task, planner: str, cfg=None):
    """The settings `planner` runs with on `task`: `cfg` if given, else the registry's defaults
    with the task's overrides (factory.planning.registry.task_settings); then prepared (PREPARE)."""
    cfg = task_settings(task, planner, cfg)
    prepare = PREPARE.get(planner)
    return prepare(task, cfg) if prepare is not None else cfg


def start_state(
    cm: ContactModel, task: Task, rng: np.random.Generator, margin: float = 0.02, box=None, object_pose=None
) -> np.ndarray:
    """Seeded start: object pose from the task's initial box (or a box of side lengths `box` around
    its centre), arms collision-free near the park pose; or, given `object_pose` (a data split's,
    drawn already), that pose and the park pose itself, nothing drawn.

    The arms start out of the way (drawn within START_SPREAD of the park pose, not anywhere in the
    joint ranges), as a robot does at the start of a task; fully random arms are often folded
    across each other, which costs transit search without changing the contact data.
    """
    assert task.park is not None, f"task {task.name} has no park pose"
    if object_pose is not None:
        # A data split's start (the paper's): the open hand, exactly, nothing drawn for it; the
        # cube may lie on the open fingers' knuckles (an offset toward them), as after a pitch.
        return np.concatenate([np.asarray(object_pose, float), task.park])
    q_obj = task.sample_object_pose(rng, box)
    for _ in range(10000):
        r = np.clip(task.park + rng.uniform(-START_SPREAD, START_SPREAD, cm.n_robot), cm.lower, cm.upper)
        q = np.concatenate([q_obj, r])
        if min_clearance(cm, q) > margin:
            return q
    raise NoStartState("no collision-free start configuration")


def given_start(task: Task, start) -> np.ndarray:
    """A job's explicit start (JobSpec.starts) as a full state: an object pose alone gets the
    arms at their park pose; a pose with joints is taken as it is."""
    x = np.asarray(start, float)
    if len(x) == task.pose_size:
        assert task.park is not None, f"task {task.name} has no park pose"
        return np.concatenate([x, task.park])
    return x


class NoStartState(FactoryError, RuntimeError):
    """The start-state sampler found no collision-free configuration."""


@dataclass(frozen=True)
class DemoResult:
    """A planned and executed demonstration with its summary figures."""

    planner: str
    seed: int
    plan: Plan
    rollout: Rollout
    plan_seconds: float
    rollout_seconds: float
    goal: np.ndarray  # the demo's goal (the task's, or drawn for it)
    # The whole plan run once in MuJoCo without resets (make_demo's `no_reset`), else None, and
    # the plans that run was made of (the roadmap plans again at each primitive boundary).
    no_reset: NoResetOutcome | None = None
    no_reset_plans: int = 0
    no_reset_rounds: tuple[ReplanRound, ...] = ()  # each of those plans' run (factory.sim.replan)

    def summary(self, task: Task) -> dict:
        task = replace(task, goal=self.goal)
        pe, oe = task.pose_errors(self.plan.final_q[: task.pose_size])
        r = self.rollout
        # A plan that says it is no demo (Plan.info["reject"]: a roadmap start that never connected)
        refused = self.plan.info.get("reject", "")
        return {
            "task": task.name,
            "planner": self.planner,
            "seed": self.seed,
            "plan_success": bool(self.plan.reached_goal),
            "accepted": bool(r.accepted and not refused),
            "reject_reason": f"plan: {refused}" if refused else r.reject_reason,
            "success": bool(r.success and r.accepted and not refused),
            "position_error": float(r.position_error),
            "orientation_error": float(r.orientation_error),
            "plan_position_error": float(pe),
            "plan_orientation_error": float(oe),
            "num_segments": self.plan.num_contact_segments,
            "num_regrasps": self.plan.num_regrasps,
            "num_steps": r.num_steps,
            "num_plan_steps": self.plan.num_steps,
            "num_episodes": len(r.episodes),
            "plan_iterations": self.plan.iterations,
            "plan_seconds": round(self.plan_seconds, 4),
            "rollout_seconds": round(self.rollout_seconds, 4),
            "goal": [float(x) for x in self.goal],
            **(
                {}
                if self.no_reset is None
                else {
                    "no_reset_success": bool(self.no_reset.success),
                    "no_reset_position_error": float(self.no_reset.position_error),
                    "no_reset_orientation_error": float(self.no_reset.orientation_error),
                    "no_reset_plans": int(self.no_reset_plans),
                }
            ),
        }


def demo_config(task: Task, planner: str, planner_cfg=None, rollout_cfg: RolloutConfig = RolloutConfig()) -> dict:
    """Every setting that shapes a demo besides its seed: planner, execution and both simulators."""
    scene = task.scene
    return {
        "planner": asdict(planner_config(task, planner, planner_cfg)),
        "rollout": asdict(rollout_cfg),
        "contact_model": asdict(scene.contact),
        "mujoco": {
            **asdict(scene.sim),
            "table": None if scene.table is None else asdict(scene.table),
            "object_damping": scene.obj.damping,
            "object_rotational_damping": scene.obj.rotational_damping,
            "object_mass": scene.obj.mass,
            "object_friction": scene.obj.friction,
        },
    }


def make_demo(
    task: Task,
    planner: str,
    seed: int,
    cm: ContactModel | None = None,
    world: MujocoWorld | None = None,
    planner_cfg=None,
    rollout_cfg: RolloutConfig = RolloutConfig(),
    q0: np.ndarray | None = None,
    split: Split | None = None,
    no_reset: bool = False,
) -> DemoResult:
    """Plan and execute one demo with `planner`'s settings `planner_cfg` (its defaults when None);
    everything random is drawn from `seed`. `split`: one of the paper's data splits
    (Task.sample_episode), None for the task's own start and goal rule. `no_reset`: also run the
    whole plan once without resets (the same execution mode; a planner that marks primitive
    boundaries plans again from the simulator's state at each, factory.sim.replan) and keep its
    outcome; the demo's data are the chunked rollout's either way."""
    entry = PLANNERS.get(planner)
    cfg = planner_config(task, planner, planner_cfg)
    cm = cm or ContactModel(task.scene)
    world = world or build_mujoco_world(task.scene)
    rng = np.random.default_rng(seed)
    if split is None:
        # The draws in the order of every dataset made so far (object, robot, goal): their bytes hold.
        start = start_state(cm, task, rng) if q0 is None else np.asarray(q0, float)
        goal = task.sample_goal(rng)
    else:  # the object's start and the goal drawn together (an adjustment start follows its goal)
        obj, goal = task.sample_episode(rng, split)
        start = start_state(cm, task, rng, object_pose=obj) if q0 is None else np.asarray(q0, float)
    if goal is not task.goal:  # a task that draws each demo's goal: plan and judge against it
        task = replace(task, goal=goal)
    t0 = time.perf_counter()
    plan = entry.plan(cm, task, start, rng, cfg)
    t1 = time.perf_counter()
    ro = rollout_plan(task, world, plan, rollout_cfg, cm)
    nr, rounds = None, 0
    runs: list[ReplanRound] = []
    if no_reset and not plan.info.get("reject"):  # (a plan that is no demo is not run again)
        regrasp = entry.execution_regrasp(cm, task, cfg) if entry.execution_regrasp is not None else None
        if entry.replans_without_resets:
            nr, rounds = execute_replanning(
                task,
                world,
                plan,
                lambda state: entry.plan(cm, task, state, rng, cfg),
                rollout_cfg,
                cm,
                regrasp,
                rounds_out=runs,
            )
        else:
            nr, rounds = execute_without_resets(task, world, plan, rollout_cfg, cm, regrasp), 1
    t2 = time.perf_counter()
    return DemoResult(planner, seed, plan, ro, t1 - t0, t2 - t1, goal, nr, rounds, tuple(runs))
