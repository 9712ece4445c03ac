"""The planning model and the MuJoCo model are compiled from one scene and must agree."""

import json
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from factory.contact.planning_model import sphere_positions
from factory.sim.mujoco_model import build_mujoco_world
from factory.sim.push import run_push


@pytest.fixture(scope="module")
def world(task):
    return build_mujoco_world(task.scene)


def test_collision_spheres_agree_at_random_configurations(cm, world):
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = np.concatenate(
            [[rng.uniform(0.4, 0.9), rng.uniform(-0.3, 0.3), rng.uniform(-3, 3)], rng.uniform(cm.lower, cm.upper)]
        )
        world.set_plan_state(q)
        np.testing.assert_allclose(world.sphere_positions(), sphere_positions(cm.pm, q), atol=1e-6)
        np.testing.assert_allclose(world.plan_state(), q, atol=1e-9)


def test_shared_parameters_reach_both_models(task, cm, world):
    m = world.model
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert m.opt.impratio == task.scene.sim.impratio and m.opt.timestep == task.scene.sim.timestep
    # The object's damping: translation and rotation, as the scene says (docs/contact_model.md, "The IiwaBimanual scene").
    d = m.dof_damping[world.obj_dof : world.obj_dof + 6]
    np.testing.assert_allclose(d, [task.scene.obj.damping] * 3 + [task.scene.obj.rotational_damping] * 3)
    np.testing.assert_allclose(m.actuator_gainprm[world.actuators, 0], task.scene.kp())  # kp = K_a
    np.testing.assert_allclose(
        m.jnt_range[[m.dof_jntid[d] for d in world.robot_dof]], np.column_stack(task.scene.joint_limits())
    )
    r = cm.pm.spheres.radius
    np.testing.assert_allclose(m.geom_size[world.sphere_geoms, 0], r)
    cyl = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "cylinder_geom")
    np.testing.assert_allclose(m.geom_size[cyl, :2], [0.3, 0.15])
    assert m.body_mass[m.geom_bodyid[cyl]] == pytest.approx(1.0)
    # the arms' plane cuts the cylinder at mid-height, and no sphere can reach the table
    P = sphere_positions(cm.pm, np.zeros(cm.nq))
    top = task.scene.table.top_height
    assert task.scene.obj.plane_height - top == pytest.approx(0.15)
    assert np.all(P[:, 2] - r > top)
    assert np.all(np.abs(P[:, 2] - task.scene.obj.plane_height) + r < 0.15 + 0.07)


def test_cylinder_rests_still_on_the_table(task, world):
    q = np.concatenate([[0.65, 0.1, 0.5], np.zeros(task.scene.n_robot)])
    q[3], q[6] = 1.6, -1.6
    world.set_plan_state(q)
    world.track(q[3:], q[3:], 1.0)
    np.testing.assert_allclose(world.plan_state()[:3], q[:3], atol=1e-3)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_push_moves_cylinder_the_same_way_in_both(task, seed):
    r = run_push(task, seed=seed)
    # The plan is quasi-dynamic (no momentum, no table friction) and MuJoCo is second order with a
    # frictionless, damped table, so the cylinder coasts a little after contact ends: same direction, and
    # a distance within 30 %, which is well inside the 10 cm success threshold of the task.
    assert np.linalg.norm(r.plan_displacement[:2]) > 0.05
    assert r.direction_cosine > 0.95
    assert 0.7 < r.distance_ratio < 1.3
    assert r.mujoco_max_penetration < 0.005


def test_factory_push_cli_prints_json_last(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "api.cli", "push", "--seed", "4"], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    assert summary["seed"] == 4 and summary["direction_cosine"] > 0.95
    bad = subprocess.run(
        [sys.executable, "-m", "api.cli", "push", "--steps", "0"], capture_output=True, text=True, timeout=120
    )
    assert bad.returncode == 2 and "--steps" in bad.stderr
    bad = subprocess.run(
        [sys.executable, "-m", "api.cli", "push", "--task", "nope"], capture_output=True, text=True, timeout=120
    )
    assert bad.returncode == 2 and "nope" in bad.stderr
