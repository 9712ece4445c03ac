"""Benchmark the contact model's hot path in contact, on one core: IiwaBimanual (default) or the
Allegro hand holding its cube (`--task allegro_hand`).

Prints the median time of the exact step (ProxSuite QP), of the smoothed step with B and c
(barrier Newton), of contact detection alone, and (IiwaBimanual) MuJoCo steps per second during
a push. Last line: one JSON object with the figures.
"""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")
if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from factory.contact import ContactModel  # noqa: E402
from factory.sim.mujoco_model import build_mujoco_world  # noqa: E402
from factory.sim.push import push_start  # noqa: E402
from factory.tasks import get_task  # noqa: E402


def median_ms(fn, repeats: int) -> float:
    fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(samples)


def contact_states(cm, task, n=20):
    """(q, u) pairs along a squeeze and a push, all with the cylinder in contact."""
    states = []
    rng = np.random.default_rng(0)
    for seed in range(n):
        q = push_start(task, seed)
        q[3] = rng.uniform(0.0, 0.1)  # left arm beside the cylinder, not touching
        q[6] = -rng.uniform(0.0, 0.1)  # right arm likewise
        q[4:6] = rng.uniform(-0.3, 0.3, 2)
        q[7:9] = rng.uniform(-0.3, 0.3, 2)
        if cm.detect(q).phi.min() < 0:
            continue
        for _ in range(6):  # squeeze the cylinder with both arms, stepping the exact model
            u = q[3:].copy()
            u[0] -= 0.03
            u[3] += 0.03
            q = cm.exact_step(q, u).q_next
        c = cm.detect(q)
        if len(c) and c.phi.min() < 0.01:
            states.append((q, np.clip(u + 0.02, cm.lower, cm.upper)))
    return states


def step_figures(cm, states, repeats: int) -> dict:
    """Median times of the exact step, the smoothed step and detection over the states."""
    exact = [median_ms(lambda q=q, u=u: cm.exact_step(q, u), repeats) for q, u in states]
    smooth = [median_ms(lambda q=q, u=u: cm.smoothed_step(q, u), repeats) for q, u in states]
    detect = [median_ms(lambda q=q: cm.detect(q), repeats) for q, _ in states]
    return {
        "states": len(states),
        "contacts_median": statistics.median([len(cm.detect(q)) for q, _ in states]),
        "exact_step_ms": round(statistics.median(exact), 4),
        "smoothed_step_ms": round(statistics.median(smooth), 4),
        "detect_ms": round(statistics.median(detect), 4),
        "newton_iterations_median": statistics.median([cm.smoothed_step(q, u).iterations for q, u in states]),
    }


def hand_states(n=20):
    """(cm, [(q, u)]): sampled four-finger grasps of the resting cube, each command squeezing
    every flexion joint 0.05 rad further in."""
    from factory.planning.hand_grasp import fingers_of, sample_hand_grasp
    from factory.tasks.allegro_hand import FINGERS, make_scene, open_pose, resting_cube_pose

    scene = make_scene()
    cm = ContactModel(scene)
    fingers = fingers_of(cm, FINGERS)
    q0 = np.concatenate([resting_cube_pose(scene), open_pose(scene)])
    rng = np.random.default_rng(0)
    states = []
    while len(states) < n:
        q = sample_hand_grasp(cm, q0, fingers, rng)
        if q is None:
            continue
        u = q[7:].copy()
        for f in fingers:
            u[list(f.joints[1:])] += 0.05
        states.append((q, np.clip(u, cm.lower, cm.upper)))
    return cm, states


def hand_main() -> dict:
    cm, states = hand_states()
    figures = {"task": "allegro_hand", **step_figures(cm, states, 30)}
    print(
        f"Allegro hand, four-finger grasps of the cube on the palm: {len(states)} states, "
        f"median {figures['contacts_median']} pairs within tolerance"
    )
    print(f"  exact step (ProxSuite QP)          {figures['exact_step_ms']:.3f} ms median")
    print(
        f"  smoothed step with B and c         {figures['smoothed_step_ms']:.3f} ms median "
        f"({figures['newton_iterations_median']} Newton iterations)"
    )
    print(f"  contact detection + Jacobians      {figures['detect_ms']:.3f} ms median")
    print(json.dumps(figures))
    return figures


def main() -> dict:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", choices=("iiwa_bimanual", "allegro_hand"), default="iiwa_bimanual")
    if p.parse_args().task == "allegro_hand":
        return hand_main()
    task = get_task("iiwa_bimanual")
    cm = ContactModel(task.scene)
    states = contact_states(cm, task)
    steps = step_figures(cm, states, 50)

    world = build_mujoco_world(task.scene)
    q0 = push_start(task, 0)
    world.set_plan_state(q0)
    u0 = q0[3:].copy()
    u1 = u0.copy()
    u1[3] += 0.2
    n = int(round(1.5 / world.model.opt.timestep))
    t0 = time.perf_counter()
    for k in range(n):  # a 1.5 s push with the command ramped every step
        world.data.ctrl[world.actuators] = u0 + (u1 - u0) * min(1.0, k / (n / 2))
        mujoco.mj_step(world.model, world.data)
    mj_rate = n / (time.perf_counter() - t0)

    figures = {
        "task": "iiwa_bimanual",
        **steps,
        "mujoco_steps_per_s": round(mj_rate),
        "mujoco_timestep_s": world.model.opt.timestep,
    }
    print(f"IiwaBimanual in contact: {len(states)} states, median {figures['contacts_median']} pairs within tolerance")
    print(f"  exact step (ProxSuite QP)          {figures['exact_step_ms']:.3f} ms median")
    print(
        f"  smoothed step with B and c         {figures['smoothed_step_ms']:.3f} ms median "
        f"({figures['newton_iterations_median']} Newton iterations)"
    )
    print(f"  contact detection + Jacobians      {figures['detect_ms']:.3f} ms median")
    print(
        f"  MuJoCo pushing, Python loop        {figures['mujoco_steps_per_s']} steps/s at dt = {world.model.opt.timestep} s"
    )
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
