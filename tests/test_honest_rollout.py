"""A demo is published only with physics in it: an empty plan and a diverged chunk are rejections."""

from dataclasses import replace

import numpy as np
import pytest

from factory.planning.plan import TRANSIT, Plan, Segment
from factory.sim.mujoco_model import build_mujoco_world
from factory.sim.rollout import RolloutConfig, rollout_plan
from factory.tasks import get_task

OPEN = RolloutConfig(execution="open-loop")


@pytest.fixture(scope="module")
def iiwa():
    return get_task("iiwa_bimanual")


def _swing(task) -> Plan:
    """Both arms swing 1.5 rad away from the park pose, the cylinder untouched."""
    obj = np.array([0.65, 0.0, 0.0])
    q = np.stack([np.concatenate([obj, task.park + a]) for a in (0.0, 0.5, 1.0, 1.5)])
    u = q[1:, 3:]
    return Plan("scripted", q[0], (Segment(TRANSIT, q, u),), reached_goal=False, iterations=0)


def test_a_plan_without_chunks_is_a_rejection_not_an_empty_demo(iiwa):
    plan = Plan("scripted", np.concatenate([[0.65, 0.0, 0.0], iiwa.park]), (), reached_goal=False, iterations=3)
    ro = rollout_plan(iiwa, build_mujoco_world(iiwa.scene), plan, OPEN)
    assert ro.episodes == () and not ro.accepted
    assert ro.reject_reason == "the plan has no chunks to execute"


def test_a_chunk_that_diverges_in_mujoco_is_rejected(iiwa):
    """With a 0.2 s timestep the stiff position servos blow up: MuJoCo warns and resets the world
    to its default state mid-chunk, which must not pass as an execution."""
    unstable = replace(iiwa.scene, sim=replace(iiwa.scene.sim, timestep=0.2))
    ro = rollout_plan(iiwa, build_mujoco_world(unstable), _swing(iiwa), OPEN)
    assert not ro.accepted
    assert ro.reject_reason.startswith("chunk 0: the simulation diverged")
    assert ro.episodes[0].divergences >= 1


def test_the_same_chunk_at_the_scene_timestep_is_accepted(iiwa):
    world = build_mujoco_world(iiwa.scene)
    ro = rollout_plan(iiwa, world, _swing(iiwa), OPEN)
    assert ro.accepted, ro.reject_reason
    assert ro.episodes[0].divergences == 0
    # The counters are cleared per chunk: a diverged world reused for a sound chunk is judged afresh.
    unstable = build_mujoco_world(replace(iiwa.scene, sim=replace(iiwa.scene.sim, timestep=0.2)))
    assert rollout_plan(iiwa, unstable, _swing(iiwa), OPEN).episodes[0].divergences >= 1
    unstable.model.opt.timestep = iiwa.scene.sim.timestep
    assert rollout_plan(iiwa, unstable, _swing(iiwa), OPEN).accepted
