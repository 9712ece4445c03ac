"""The closed-loop evaluation's success test holds a policy to the tests its data passed: an
episode whose cylinder tipped over, or left the pose bounds, is a failure with its reason."""

import mujoco
import numpy as np
import pytest

import factory.sim.evaluation as ev
from factory.sim.mujoco_model import object_tilt
from factory.tasks import get_task

TASK = "iiwa_bimanual"


def _teleporting_worlds(monkeypatch, scripts):
    """Worlds whose `track` puts the object at the next pose of its script instead of simulating:
    (x, y, yaw, tilt about the body's x axis); the last pose is held once the script runs out."""
    real = ev.build_mujoco_world
    left = iter(scripts)

    def build(scene):
        w = real(scene)
        poses = list(next(left))

        def track(u_from, u_to, duration):
            x, y, yaw, tilt = poses.pop(0) if len(poses) > 1 else poses[0]
            # R = Rz(yaw) Rx(tilt): the yaw the planner reads stays `yaw`, the axis tilts by `tilt`.
            cy, sy, ct, st = np.cos(yaw / 2), np.sin(yaw / 2), np.cos(tilt / 2), np.sin(tilt / 2)
            q = w.data.qpos
            q[w.obj_qpos : w.obj_qpos + 7] = [x, y, scene.obj.plane_height, cy * ct, cy * st, sy * st, sy * ct]
            q[w.robot_qpos] = u_to
            mujoco.mj_forward(w.model, w.data)

        w.track = track
        return w

    monkeypatch.setattr(ev, "build_mujoco_world", build)


def test_a_tipped_or_escaped_object_at_the_goal_is_no_success(monkeypatch):
    task = get_task(TASK)
    gx, gy, gyaw = task.goal
    start = np.concatenate([[gx - 0.1, gy + 0.2, 0.0], task.park])
    _teleporting_worlds(
        monkeypatch,
        [
            [(gx, gy, gyaw, 1.2)],  # at the goal's position and yaw, lying on its side
            [(task.pose_ub[0] + 0.05, gy, 0.0, 0.0), (gx, gy, gyaw, 0.0)],  # out of the bounds, then back
            [(gx - 0.05, gy, 1.0, 0.1), (gx, gy, gyaw, 0.1)],  # a slight tilt on the way: success
        ],
    )
    n = 3
    h_a = 4

    def act(obs, goal, seed, init):
        return np.tile(obs[:, -1:, 3:], (1, h_a, 1))

    res = ev.rollout(
        act, TASK, task.data_dt, 3, h_a, n, 0, ev.EvalConfig(time_limit=1.0), starts=np.tile(start, (n, 1))
    )
    assert task.is_success(res.trajectories[0][-1][:3])  # the final pose alone meets the thresholds
    assert res.outcome.tolist() == [ev.TIPPED_OVER, ev.LEFT_BOUNDS, ev.SUCCESS]
    assert res.success.tolist() == [False, False, True]
    assert res.max_tilt[0] == pytest.approx(1.2) and res.max_tilt[2] == pytest.approx(0.1)
    m = res.metrics()
    assert (m["success_rate"], m["tipped_over"], m["left_bounds"], m["timeouts"]) == (pytest.approx(1 / 3), 1, 1, 0)
    assert m["tilt_limit_rad"] == ev.DATA_MAX_TILT == 0.3
    assert "1 tipped the object over, 1 pushed it out of the pose bounds" in ev.format_metrics(m)


def test_episode_end_uses_the_datas_bounds_and_tilt_limit():
    task = get_task(TASK)
    goal = task.goal
    assert ev.episode_end(task, goal, 0.0) == ev.SUCCESS
    assert ev.episode_end(task, goal, ev.DATA_MAX_TILT + 0.01) == ev.TIPPED_OVER
    assert ev.episode_end(task, goal, 0.5, max_tilt=0.6) == ev.SUCCESS
    assert ev.episode_end(task, [task.pose_lb[0] - 0.01, 0.0, goal[2]], 0.0) == ev.LEFT_BOUNDS
    assert ev.episode_end(task, [goal[0] - 0.2, 0.0, 0.0], 0.0) is None  # still running
    with pytest.raises(ValueError, match="max_tilt"):
        ev.EvalConfig(max_tilt=0.0)


def test_the_teleport_tilts_the_object_as_object_tilt_reads_it(monkeypatch):
    # The scripted worlds above measure what the evaluation measures: a check of the fixture.
    task = get_task(TASK)
    _teleporting_worlds(monkeypatch, [[(0.6, 0.1, 2.0, 0.7)]])
    w = ev.build_mujoco_world(task.scene)
    w.track(task.park, task.park, 0.1)
    assert object_tilt(w) == pytest.approx(0.7) and w.plan_state()[:3] == pytest.approx([0.6, 0.1, 2.0])
