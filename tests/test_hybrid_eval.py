"""Closed-loop evaluation on the AllegroHand: per-episode goals, the paper's starts, drops, and the
hybrid policy's switch from the main to the adjustment policy."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factory import se3
from factory.sim import evaluation as ev
from factory.tasks import get_task

TASK = "allegro_hand_easy"


def test_hand_episodes_start_open_at_a_canonical_orientation_with_goals_of_the_task():
    task = get_task(TASK)
    q0, goals = ev.initial_episodes(task, 6, seed=11)
    again, goals2 = ev.initial_episodes(task, 6, seed=11)
    np.testing.assert_array_equal(q0, again)
    np.testing.assert_array_equal(goals, goals2)
    canon = se3.canonical_rotations()
    for q, g in zip(q0, goals):
        np.testing.assert_array_equal(q[7:], task.park)  # the open hand
        r = Rotation.from_quat(q[3:7])
        assert min((c.inv() * r).magnitude() for c in canon) < 1e-9  # a canonical orientation
        assert np.all(np.abs(q[:2] - task.init_pose[:2]) <= task.init_size / 2 + 1e-12)  # palm centre
        # Easy goals: a canonical orientation turned about the vertical by at most 45 degrees
        gr = Rotation.from_quat(g[3:7])
        assert min((Rotation.from_euler("z", -se3.yaw(g)) * gr * c.inv()).magnitude() for c in canon) < 0.8
    many, many_goals = ev.initial_episodes(task, 200, seed=12)
    assert not any(task.is_success(q[:7], g) for q, g in zip(many, many_goals))  # no episode starts at its goal
    hard = ev.initial_episodes(get_task("allegro_hand_hard"), 6, seed=11)[1]
    assert not np.allclose(hard, goals)


def _starting(task, rot: Rotation):
    return np.concatenate([se3.resting_pose(np.array(task.init_pose[:3]), rot, task.half_sizes), task.park])


def test_the_hybrid_switch_fires_at_the_nearest_canonical_orientation_and_never_before():
    """Scripted episodes on an open hand that holds still: the cube rests where it starts. Episode
    0 starts at the canonical orientation nearest its goal: the main policy hands over after the
    settle time, the hand opens, and the adjustment policy then sees only states from after the
    switch. Episode 1 rests at another canonical orientation: it never switches."""
    task = get_task(TASK)
    goal = se3.resting_pose(np.array(task.init_pose[:3]), Rotation.from_euler("z", 0.5), task.half_sizes)
    starts = np.array([_starting(task, Rotation.identity()), _starting(task, Rotation.from_euler("x", np.pi / 2))])
    calls = {"main": [], "adjust": []}

    def hold(name, h_a):
        def act(obs, g, seed, init):
            calls[name].append((obs.copy(), g.copy()))
            return np.tile(task.park.astype(np.float32), (len(obs), h_a, 1))

        return act

    hyb = ev.HybridConfig(tolerance=0.2, settle_time=0.5, open_time=0.25)
    res = ev.rollout(
        hold("main", 8),
        TASK,
        task.data_dt,
        3,
        8,
        2,
        0,
        ev.EvalConfig(time_limit=3.0),
        starts=starts,
        goals=np.array([goal, goal]),
        adjust=ev.Actor(hold("adjust", 8), 4, 8, 8),
        hybrid=hyb,
    )
    settle = int(round(hyb.settle_time / task.data_dt))
    assert res.switch_step.tolist() == [settle, -1]
    assert res.metrics()["switched"] == 1
    assert "1 switched to the adjustment policy" in ev.format_metrics(res.metrics())
    # the main policy planned for both until the switch, then for episode 1 alone
    assert all(len(o) == 2 for o, _ in calls["main"][:2]) and len(calls["main"][-1][0]) == 1
    # the adjustment policy: episode 0 only, its history begins after the hand opened
    first_obs, first_goal = calls["adjust"][0]
    assert len(first_obs) == 1 and np.allclose(first_goal[0], goal)
    opened = settle + int(round(hyb.open_time / task.data_dt))
    np.testing.assert_array_equal(first_obs[0], np.tile(res.trajectories[0][opened], (4, 1)))
    assert res.outcome.tolist() == [ev.TIMEOUT, ev.TIMEOUT]  # nothing turned the cube to the goal


def test_a_cube_off_the_hand_is_dropped():
    task = get_task(TASK)
    off = np.array(task.init_pose, float)
    off[2] = task.pose_lb[2] - 0.02
    assert ev.episode_end(task, off, 0.0, goal=task.goal) == ev.DROPPED
    assert ev.episode_end(task, task.goal, 0.0, goal=task.goal) == ev.SUCCESS
    far = se3.yaw_goal(task.goal, 1.0)
    assert ev.episode_end(task, task.goal, 0.0, goal=far) is None  # judged against the episode's goal


def test_hybrid_settings_are_checked():
    with pytest.raises(ev.BadEvalConfig, match="tolerance"):
        ev.HybridConfig(tolerance=0.0)
