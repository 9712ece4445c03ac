"""A scripted push run in the planning model and in MuJoCo side by side (the `factory push` demo).

The left arm is parked away from the cylinder; the right arm lies straight beside it and its
first joint sweeps toward +y, pushing the cylinder. Each planning step applies one command with
the exact quasi-dynamic step; MuJoCo tracks the same commands with its position actuators, ramped
over the same step length, then holds the last one until the world settles.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from factory.contact import ContactModel
from factory.sim.mujoco_model import build_mujoco_world
from factory.tasks import Task

SETTLE_S = 1.0


@dataclass(frozen=True)
class PushReport:
    """What happened to the object in both simulators."""

    seed: int
    steps: int
    start_pose: list[float]
    plan_displacement: list[float]  # [dx, dy, dyaw] in the quasi-dynamic model
    mujoco_displacement: list[float]  # the same in MuJoCo
    direction_cosine: float  # of the two xy displacements
    distance_ratio: float  # |MuJoCo xy displacement| / |planning xy displacement|
    mujoco_max_penetration: float
    plan_wall_s: float
    mujoco_wall_s: float

    def to_dict(self) -> dict:
        return asdict(self)


def push_start(task: Task, seed: int) -> np.ndarray:
    """The start configuration of the scripted push, with the cylinder's pose jittered by `seed`."""
    rng = np.random.default_rng(seed)
    x = task.goal[0] + rng.uniform(-0.05, 0.05)
    y = rng.uniform(-0.02, 0.02)
    q_robot = np.zeros(task.scene.n_robot)
    q_robot[0] = 0.8  # left arm's first joint: swung away from the cylinder
    return np.concatenate([[x, y, 0.0], q_robot])


def run_push(task: Task, seed: int = 0, steps: int = 15, sweep: float = 0.012) -> PushReport:
    """Push the cylinder with the right arm in both simulators and compare the displacements."""
    cm = ContactModel(task.scene)
    world = build_mujoco_world(task.scene)
    q0 = push_start(task, seed)
    joint = task.scene.joint_names().index("iiwa_right/joint_1")
    commands = [q0[cm.pm.n_obj_q :].copy()]
    for _ in range(steps):
        u = commands[-1].copy()
        u[joint] += sweep
        commands.append(u)

    t0 = time.perf_counter()
    q, prev = q0, None
    for u in commands[1:]:
        prev = cm.exact_step(q, u, warm_start=prev)
        q = prev.q_next
    plan_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    world.set_plan_state(q0)
    for u_from, u_to in zip(commands[:-1], commands[1:]):
        world.track(u_from, u_to, cm.params.h)
    world.track(commands[-1], commands[-1], SETTLE_S)
    mj_s = time.perf_counter() - t0
    qm = world.plan_state()

    d_plan = q[:3] - q0[:3]
    d_mj = qm[:3] - q0[:3]
    n_p, n_m = np.linalg.norm(d_plan[:2]), np.linalg.norm(d_mj[:2])
    return PushReport(
        seed=seed,
        steps=steps,
        start_pose=q0[:3].round(6).tolist(),
        plan_displacement=d_plan.round(6).tolist(),
        mujoco_displacement=d_mj.round(6).tolist(),
        direction_cosine=float(d_plan[:2] @ d_mj[:2] / max(float(n_p * n_m), 1e-12)),
        distance_ratio=float(n_m / max(float(n_p), 1e-12)),
        mujoco_max_penetration=world.max_penetration(),
        plan_wall_s=plan_s,
        mujoco_wall_s=mj_s,
    )
