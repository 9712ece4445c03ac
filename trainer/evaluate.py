"""Closed-loop evaluation in the MuJoCo execution model, all episodes batched through the policy.

Each episode starts with the object uniform in the paper's 0.3 m x 0.6 m test region around the
goal (yaw 0) and the arms near their park pose; the policy sees the last h_o states and the goal,
its action chunk is executed step by step (each command tracked for dt, as in data collection),
then it replans, until the time limit. Success is judged on the final object pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from trainer.policy import Policy

TEST_BOX = (0.3, 0.6)  # m, side lengths of the evaluation start region (x, y)


@dataclass(frozen=True)
class EvalResult:
    success: np.ndarray  # (N,) bool
    position_error: np.ndarray  # (N,) m
    orientation_error: np.ndarray  # (N,) rad
    trajectories: list  # per episode: (T, S) executed states
    chunk_ms: float  # mean inference time of one batched action chunk

    def metrics(self) -> dict:
        def ms(x):
            return (float(np.mean(x)), float(np.std(x))) if len(x) else (None, None)

        ok = self.success
        pm, ps = ms(self.position_error)
        om, os_ = ms(self.orientation_error)
        spm, sps = ms(self.position_error[ok])
        som, sos = ms(self.orientation_error[ok])
        return {"episodes": int(len(ok)), "success_rate": float(np.mean(ok)) if len(ok) else 0.0,
                "position_error_mean": pm, "position_error_std": ps,
                "orientation_error_mean": om, "orientation_error_std": os_,
                "success_position_error_mean": spm, "success_position_error_std": sps,
                "success_orientation_error_mean": som, "success_orientation_error_std": sos,
                "chunk_ms": round(self.chunk_ms, 2)}


def initial_states(task, n: int, seed: int) -> np.ndarray:
    """n start configurations [object, robots] drawn from `seed` (the same for every checkpoint)."""
    from factory.contact import ContactModel
    from factory.demo import start_state

    cm = ContactModel(task.scene)
    rng = np.random.default_rng(seed)
    return np.array([start_state(cm, task, rng, box=TEST_BOX) for _ in range(n)])


def evaluate(policy: Policy, episodes: int, seed: int, time_limit: float = 60.0, starts=None) -> EvalResult:
    """Run `episodes` closed-loop episodes of `time_limit` seconds each."""
    import time as _time

    from factory.mujoco_model import build_mujoco_world
    from factory.tasks import get_task

    task = get_task(policy.meta["task"])
    dt = float(policy.meta.get("dt", task.data_dt))
    h_o, h_a = policy.cfg.obs_horizon, policy.cfg.action_horizon
    q0 = initial_states(task, episodes, seed) if starts is None else np.asarray(starts)
    worlds = [build_mujoco_world(task.scene) for _ in range(episodes)]
    n_o = worlds[0].n_obj_q
    for w, q in zip(worlds, q0):
        w.set_plan_state(q)
    states = [[_observe(w, q[2])] for w, q in zip(worlds, q0)]
    prev = [q[n_o:].copy() for q in q0]
    goal = np.tile(task.goal.astype(np.float32), (episodes, 1))
    gen = torch.Generator().manual_seed(seed)
    steps = int(round(time_limit / dt))
    chunk_times = []
    t = 0
    while t < steps:
        obs = np.array([[s[max(0, len(s) - h_o + i)] for i in range(h_o)] for s in states], np.float32)
        t0 = _time.perf_counter()
        actions = policy.act(obs, goal, gen)
        chunk_times.append((_time.perf_counter() - t0) * 1e3)
        for k in range(min(h_a, steps - t)):
            for i, w in enumerate(worlds):
                cmd = actions[i, k].astype(np.float64)
                w.track(prev[i], cmd, dt)
                prev[i] = cmd
                states[i].append(_observe(w, states[i][-1][2]))
            t += 1
    final = np.array([s[-1][:3] for s in states])
    errs = np.array([task.pose_errors(p) for p in final])
    success = np.array([task.is_success(p) for p in final])
    return EvalResult(success, errs[:, 0], errs[:, 1], [np.array(s) for s in states], float(np.mean(chunk_times)))


def _observe(world, prev_yaw: float) -> np.ndarray:
    """[x, y, yaw, joints] with yaw unwrapped next to the previous yaw, as the recorded data is."""
    q = world.plan_state().astype(np.float64)
    q[2] = prev_yaw + (q[2] - prev_yaw + np.pi) % (2 * np.pi) - np.pi
    return q.astype(np.float32)
