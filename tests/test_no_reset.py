"""The plan executed once with no reset between chunks (`execute_without_resets`), against the
chunked rollout that resets each chunk to its planned start."""

from dataclasses import replace

import numpy as np
import pytest

from factory.planning.greedy import GreedyConfig
from factory.sim.demo import make_demo
from factory.sim.mujoco_model import build_mujoco_world
from factory.sim.rollout import (
    RolloutConfig,
    chunk_plan,
    execute_chunk,
    execute_chunks_without_resets,
    execute_without_resets,
    rollout_plan,
)

# The small greedy demo of tests/test_planners.py: a 0.4 rad turn, seed 3 (a transit, then one push).
START = np.array([0.65, 0.0, 0.0])
SMALL = GreedyConfig(max_grasps=20, max_segments=8)
MODES = ("open-loop", "closed-loop")


@pytest.fixture(scope="module")
def small_task(task):
    return replace(task, goal=START + np.array([0.0, 0.0, 0.4]))


@pytest.fixture(scope="module")
def small_demo(small_task, task, cm):
    q0 = np.concatenate([START, task.park])
    return make_demo(small_task, "greedy", seed=3, cm=cm, planner_cfg=SMALL, q0=q0)


@pytest.fixture(scope="module")
def world(small_task):
    return build_mujoco_world(small_task.scene)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("which", [0, 1])
def test_one_chunk_without_resets_is_the_reset_execution_of_it(small_task, small_demo, world, cm, mode, which):
    """A one-chunk view from the chunk's planned start: the same samples and the same final
    state as `execute_chunk` (chunk 0 is the approach, chunk 1 the push, closed loop there)."""
    cfg = RolloutConfig(execution=mode)
    chunks = chunk_plan(small_demo.plan)
    assert len(chunks) >= 2
    chunk = chunks[which]
    ref = execute_chunk(world, chunk, small_task.data_dt, cfg, small_task, cm)
    ref_state = world.plan_state()
    out = execute_chunks_without_resets(small_task, world, [chunk], chunk.steps()[0][0], cfg, cm)
    assert out.num_samples == len(ref) > 0
    assert np.max(np.abs(out.final_state - ref_state)) < 1e-9
    assert np.max(np.abs(out.final_pose - ref.object_pose[-1])) < 1e-9
    assert out.bridged_chunks == 0 and out.divergences == ref.divergences == 0


@pytest.mark.parametrize("mode", MODES)
def test_the_second_chunk_starts_where_the_first_ended(small_task, small_demo, world, cm, mode):
    cfg = RolloutConfig(execution=mode)
    chunks = chunk_plan(small_demo.plan)
    execute_chunk(world, chunks[0], small_task.data_dt, cfg, small_task, cm)
    after_first = world.plan_state()
    planned = chunks[1].steps()[0][0]
    # The approach ends short of its plan (the arms lag, they nudge the cylinder): a difference
    # that a reset would erase.
    assert np.max(np.abs(after_first - planned)) > 1e-4
    out = execute_without_resets(small_task, world, small_demo.plan, cfg, cm)
    assert len(out.chunk_starts) == len(chunks)
    assert np.max(np.abs(out.chunk_starts[0] - small_demo.plan.q0)) < 1e-12
    assert np.max(np.abs(out.chunk_starts[1] - after_first)) < 1e-9
    assert np.max(np.abs(out.chunk_starts[1] - planned)) > 1e-4
    # And so the whole execution differs from the chunked rollout's, which reset chunk 1.
    ro = rollout_plan(small_task, world, small_demo.plan, cfg, cm)
    assert np.max(np.abs(out.final_pose - ro.episodes[-1].object_pose[-1])) > 1e-9


@pytest.mark.parametrize("mode", MODES)
def test_outcome_errors_are_the_tasks_errors_of_its_final_pose(small_task, small_demo, world, cm, mode):
    out = execute_without_resets(small_task, world, small_demo.plan, RolloutConfig(execution=mode), cm)
    dp, dr = small_task.pose_errors(out.final_pose)
    assert out.position_error == dp and out.orientation_error == dr
    assert out.reached_goal == small_task.is_success(out.final_pose)
    assert out.execution == mode
    # The executed object ends near the world's own final state (one dt of holding apart).
    assert np.max(np.abs(out.final_pose[:2] - out.final_state[:2])) < 5e-3
    # A 0.4 rad turn stays in bounds, upright, with no divergence, and meets the goal unreset.
    assert out.accepted and out.success
    # Deterministic: a second execution on the same world gives the same outcome.
    again = execute_without_resets(small_task, world, small_demo.plan, RolloutConfig(execution=mode), cm)
    assert np.array_equal(again.final_state, out.final_state)


def test_a_tight_bound_is_seen_on_every_sample(small_task, small_demo, world, cm):
    cfg = RolloutConfig(execution="open-loop")
    out = execute_without_resets(small_task, world, small_demo.plan, cfg, cm)
    tight = replace(small_task, pose_ub=np.array([float(out.final_pose[0]) + 1e-3, 0.35, np.pi]))
    x_end = out.final_pose[0]
    bounded = execute_without_resets(tight, world, small_demo.plan, cfg, cm)
    assert x_end < tight.pose_ub[0] and not bounded.within_bounds and not bounded.accepted
