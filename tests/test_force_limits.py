"""Actuator torque limits: the URDF's effort limits are read into the scene, and MuJoCo caps its
position actuators at them (or at one override for every joint) only when SimParams asks."""

import dataclasses
import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

from factory.contact.scene import Pose, SimParams
from factory.contact.urdf import load_robot
from factory.errors import BadConfig
from factory.sim.mujoco_model import build_mujoco_spec, build_mujoco_world
from factory.tasks import get_task
from factory.tasks.allegro_hand import make_scene, open_pose, resting_cube_pose, urdf_path


@pytest.fixture(scope="module")
def hand():
    return make_scene()


def _with_sim(scene, **change):
    return dataclasses.replace(scene, sim=dataclasses.replace(scene.sim, **change))


def _urdf_efforts() -> dict[str, float]:
    root = ET.parse(urdf_path()).getroot()
    return {
        str(j.get("name")): float(str(j.find("limit").get("effort")))  # type: ignore[union-attr]
        for j in root.findall("joint")
        if j.get("type") == "revolute"
    }


def _peak_force(world, offset: float, steps: int = 300) -> np.ndarray:
    """Peak |actuator_force| per actuator (planner order) while every joint is commanded `offset`
    rad past the open hand (clipped into its range), the cube resting on the palm."""
    scene = world.scene
    q0 = open_pose(scene)
    world.set_plan_state(np.concatenate([resting_cube_pose(scene), q0]))
    lower, upper = scene.joint_limits()
    world.data.ctrl[world.actuators] = np.clip(q0 + offset, lower, upper)
    peak = np.zeros(len(world.actuators))
    for _ in range(steps):
        mujoco.mj_step(world.model, world.data)
        peak = np.maximum(peak, np.abs(world.data.actuator_force[world.actuators]))
    return peak


def test_the_parsed_effort_limits_are_the_urdfs(hand):
    efforts = _urdf_efforts()
    joints = hand.robots[0].actuated()
    assert len(joints) == 16 and {j.name for j in joints} == set(efforts)
    assert {j.name: j.effort for j in joints} == efforts


def test_with_the_flag_each_actuator_is_capped_at_its_joints_effort(hand):
    world = build_mujoco_world(_with_sim(hand, actuator_force_limits=True))
    efforts = np.array([j.effort for _, j in hand.actuated_joints()])
    m = world.model
    assert np.all(m.actuator_forcelimited[world.actuators] == 1)
    np.testing.assert_array_equal(m.actuator_forcerange[world.actuators], np.column_stack([-efforts, efforts]))
    # 0.3 rad at kp = 100 asks 30 N m; the URDF's 15 N m caps it (and the cap is reached).
    peak = _peak_force(world, 0.3)
    assert np.all(peak <= efforts + 1e-9)
    assert np.isclose(peak.max(), efforts.max())


def test_an_override_caps_every_actuator_at_one_value(hand):
    world = build_mujoco_world(_with_sim(hand, actuator_force_limits=True, actuator_force_limit=0.7))
    m = world.model
    np.testing.assert_array_equal(m.actuator_forcerange[world.actuators], [[-0.7, 0.7]] * 16)
    peak = _peak_force(world, 0.3)
    assert np.all(peak <= 0.7 + 1e-9) and np.isclose(peak.max(), 0.7)


def test_without_the_flag_the_actuators_are_unlimited(hand):
    world = build_mujoco_world(hand)
    m = world.model
    assert not np.any(m.actuator_forcelimited) and not np.any(m.actuator_forcerange)
    assert _peak_force(world, 0.3).max() > 15.0  # what the cap above takes away


def test_the_iiwa_model_is_unchanged_by_default():
    task = get_task("iiwa_bimanual")
    assert not task.scene.sim.actuator_force_limits and task.scene.sim.actuator_force_limit is None
    xml = build_mujoco_spec(task.scene).to_xml()
    assert "forcerange" not in xml and "forcelimited" not in xml
    m = build_mujoco_world(task.scene).model
    assert not np.any(m.actuator_forcelimited) and not np.any(m.actuator_forcerange)


def test_a_joint_without_an_effort_stays_unlimited(tmp_path):
    urdf = tmp_path / "two.urdf"
    urdf.write_text(
        """<robot name="two">
  <link name="base"/><link name="a"/><link name="b"/>
  <joint name="j0" type="revolute"><parent link="base"/><child link="a"/>
    <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="2.5" velocity="1"/></joint>
  <joint name="j1" type="revolute"><parent link="a"/><child link="b"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 1 0"/><limit lower="-1" upper="1"/></joint>
</robot>"""
    )
    robot = load_robot(urdf, "two", Pose(), lambda link, prim: (), {"j0": 10.0, "j1": 10.0})
    assert [j.effort for j in robot.actuated()] == [2.5, 0.0]
    scene = dataclasses.replace(make_scene(), robots=(robot,), sim=SimParams(actuator_force_limits=True))
    m = build_mujoco_spec(scene).compile()
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"two/{n}") for n in ("j0", "j1")]
    assert list(m.actuator_forcelimited[ids]) == [1, 0]
    np.testing.assert_array_equal(m.actuator_forcerange[ids], [[-2.5, 2.5], [0.0, 0.0]])


def test_a_negative_effort_is_refused(tmp_path):
    urdf = tmp_path / "bad.urdf"
    urdf.write_text(
        """<robot name="bad"><link name="base"/><link name="a"/>
  <joint name="j0" type="revolute"><parent link="base"/><child link="a"/>
    <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="-1"/></joint></robot>"""
    )
    with pytest.raises(BadConfig, match="negative effort"):
        load_robot(urdf, "bad", Pose(), lambda link, prim: (), {"j0": 1.0})


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"actuator_force_limit": 0.7}, "needs actuator_force_limits=True"),
        ({"actuator_force_limits": True, "actuator_force_limit": 0.0}, "must be positive"),
    ],
)
def test_bad_force_limit_settings_are_refused(kwargs, match):
    with pytest.raises(BadConfig, match=match):
        SimParams(**kwargs)
