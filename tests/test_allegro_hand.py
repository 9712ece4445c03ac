"""The AllegroHand scene: the URDF read into the scene, both simulators compiled from it agree,
the cube rests on the open palm in both, and the contact model's B is right on the hand."""

import numpy as np
import pinocchio as pin
import pytest

from factory.contact import ContactModel
from factory.contact.planning_model import sphere_positions
from factory.contact.scene import sphere_names
from factory.sim.mujoco_model import build_mujoco_world
from factory.tasks.allegro_hand import CUBE, make_scene, open_pose, palm_top, resting_cube_pose, urdf_path

TIPS = [f"link_{k}.0_tip" for k in (3, 7, 11, 15)]
NAMES = sphere_names(make_scene())


@pytest.fixture(scope="module")
def scene():
    return make_scene()


@pytest.fixture(scope="module")
def cm(scene):
    return ContactModel(scene)


@pytest.fixture(scope="module")
def world(scene):
    return build_mujoco_world(scene)


def _random_q(cm, rng):
    return np.concatenate([resting_cube_pose(cm.scene), rng.uniform(cm.lower, cm.upper)])


def test_the_scene_follows_the_urdf_at_random_joint_angles(scene, cm):
    """Tip positions of the scene's planning model against Pinocchio's own reading of the URDF."""
    ref = pin.buildModelFromUrdf(str(urdf_path()))
    data = ref.createData()
    base = scene.robots[0].base.matrix()
    hand = scene.robots[0]
    names = [j.name for j in hand.actuated()]
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = _random_q(cm, rng)
        qr = np.zeros(ref.nq)
        for name, value in zip(names, q[7:]):
            qr[ref.joints[ref.getJointId(name)].idx_q] = value
        pin.framesForwardKinematics(ref, data, qr)
        P = sphere_positions(cm.pm, q)
        for tip in TIPS:
            k = [i for i, n in enumerate(NAMES) if n.startswith(f"allegro/{tip}/")][0]
            want = base @ data.oMf[ref.getFrameId(tip)].homogeneous @ np.r_[hand.link(tip).spheres[0].center, 1.0]
            np.testing.assert_allclose(P[k], want[:3], atol=1e-9)


def test_both_simulators_place_every_sphere_alike(cm, world):
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = _random_q(cm, rng)
        world.set_plan_state(q)
        np.testing.assert_allclose(world.sphere_positions(), sphere_positions(cm.pm, q), atol=1e-6)
        np.testing.assert_allclose(world.plan_state(), q, atol=1e-9)


def test_the_hand_is_palm_up_with_the_cube_on_the_palm(scene, cm):
    q = np.concatenate([resting_cube_pose(scene), open_pose(scene)])
    from factory.contact.detection import clearance

    assert q[2] - CUBE / 2 == pytest.approx(palm_top(scene))
    c = cm.detect(q)
    # The cube's bottom face on the palm box: its 3 x 3 surface points (corners, edge midpoints,
    # centre) touch, with upward normals.
    touching = c.phi < 1e-9
    assert touching.sum() == 9 and np.allclose(c.phi[touching], 0.0, atol=1e-12)
    assert np.allclose(c.normal[touching], [0.0, 0.0, -1.0])  # from the cube's corner toward the palm
    to_cube, _ = clearance(cm.pm, q)
    assert to_cube.min() > 0.002  # the open fingers and thumb are clear of the cube


def test_the_cube_rests_on_the_open_palm_in_both_simulators(scene, cm, world):
    q0 = np.concatenate([resting_cube_pose(scene), open_pose(scene)])
    q0[2] += 0.002  # dropped from 2 mm
    world.set_plan_state(q0)
    world.track(q0[7:], q0[7:], 1.0)
    q = world.plan_state()
    assert abs(q[2] - (palm_top(scene) + CUBE / 2)) < 2e-3 and np.linalg.norm(q[:2] - q0[:2]) < 3e-3
    q = q0.copy()
    for _ in range(20):  # one second of quasi-dynamic steps under gravity, fingers held open
        q = cm.exact_step(q, q0[7:]).q_next
    assert abs(q[2] - (palm_top(scene) + CUBE / 2)) < 2e-3 and np.linalg.norm(q[:2] - q0[:2]) < 3e-3
    assert abs(np.linalg.norm(q[3:7]) - 1.0) < 1e-9


def test_B_matches_finite_differences_on_the_hand(scene, cm):
    """A grasp: the cube on the palm with every finger curled onto it; d/du of the tangent
    displacement by central differences."""
    q = np.concatenate([resting_cube_pose(scene), open_pose(scene)])
    u = open_pose(scene)
    u[[1, 2, 5, 6, 9, 10]] = 0.9  # index, middle and ring fingers curl over the cube
    u[[12, 13]] = [1.2, 0.6]
    q[7:] = u - 0.05
    r = cm.smoothed_step(q, u)
    assert len(cm.detect(q)) >= 3
    eps = 1e-6
    for j in (1, 5, 9, 13):
        du = np.zeros(cm.n_robot)
        du[j] = eps
        fd = (
            cm.pm.difference(q, cm.smoothed_step(q, u + du).q_next)
            - cm.pm.difference(q, cm.smoothed_step(q, u - du).q_next)
        ) / (2 * eps)
        np.testing.assert_allclose(r.B[:, j], fd, atol=2e-5 * max(1.0, np.abs(fd).max()))


def test_a_grasp_sample_touches_the_cube_with_every_finger_and_nothing_collides(scene, cm):
    from factory.contact.detection import clearance
    from factory.planning.hand_grasp import HandGraspConfig, fingers_of, sample_hand_grasp
    from factory.tasks.allegro_hand import FINGERS

    fingers = fingers_of(cm, FINGERS)
    assert [len(f.joints) for f in fingers] == [4, 4, 4, 4] and all(f.spheres for f in fingers)
    q0 = np.concatenate([resting_cube_pose(scene), open_pose(scene)])
    cfg = HandGraspConfig()
    rng = np.random.default_rng(5)
    grasps = [g for g in (sample_hand_grasp(cm, q0, fingers[1:], rng, cfg) for _ in range(10)) if g is not None]
    assert len(grasps) >= 5
    for g in grasps:
        to_cube, _ = clearance(cm.pm, g)
        for f in fingers[1:]:
            assert cfg.min_gap <= to_cube[list(f.contact)].min() <= cfg.max_gap  # fingertip within tolerance
        assert to_cube.min() >= -1e-9  # no sphere inside the cube
        P = sphere_positions(cm.pm, g)
        r = cm.pm.spheres.radius
        for a in fingers:
            for b in fingers:
                if a.name < b.name:
                    ia, ib = list(a.spheres), list(b.spheres)
                    d = np.linalg.norm(P[ia][:, None] - P[ib][None], axis=-1) - r[ia][:, None] - r[ib][None]
                    assert d.min() > 0, (a.name, b.name)  # fingers clear of one another
        assert np.all(g[7:] >= cm.lower) and np.all(g[7:] <= cm.upper)
        assert np.array_equal(g[7:][list(fingers[0].joints)], q0[7:][list(fingers[0].joints)])  # index left open


def test_bad_hand_input_is_refused_clearly(cm, scene):
    from factory.contact import InvalidInput

    q = np.concatenate([resting_cube_pose(scene), open_pose(scene)])
    q[3:7] = [0.0, 0.0, 0.0, 2.0]
    with pytest.raises(InvalidInput, match="quaternion"):
        cm.detect(q)
    q = np.concatenate([resting_cube_pose(scene), open_pose(scene)])
    q[7 + 12] = 0.0  # the thumb's base below its lower limit
    with pytest.raises(InvalidInput, match="joint_12.0"):
        cm.detect(q)


def test_the_smoothed_model_holds_the_cube_on_the_palm(scene, cm):
    """Two seconds of smoothed steps with the hand open: the cube floats a few millimetres on the
    barrier's force at a distance and stays on the palm."""
    q = np.concatenate([resting_cube_pose(scene), open_pose(scene)])
    u = q[7:].copy()
    for _ in range(40):
        q = cm.smoothed_step(q, u).q_next
        q[7:] = np.clip(q[7:], cm.lower, cm.upper)  # the compliant joints may lean past a limit
    rest = resting_cube_pose(scene)
    # (7 mm with the nine surface points under the cube; under the contact tolerance, 1 cm)
    assert 0.0 < q[2] - rest[2] < 0.01 and np.linalg.norm(q[:2] - rest[:2]) < 0.01


def test_a_sideways_finger_sweep_turns_the_cube_the_same_way_in_both_simulators(scene, cm, world):
    """From sampled four-finger grasps, squeeze, then sweep the index or ring finger sideways
    (its abduction joint, 0.02 rad a step for 15 steps). Wherever the planner's exact model turns
    the cube by more than 0.02 rad, MuJoCo, tracking the same commands, turns it the same way."""
    from factory.planning.hand_grasp import fingers_of, sample_hand_grasp
    from factory.se3 import yaw
    from factory.tasks.allegro_hand import FINGERS

    fingers = fingers_of(cm, FINGERS)
    rng = np.random.default_rng(3)
    q0 = np.concatenate([resting_cube_pose(scene), open_pose(scene)])
    turned = 0
    for _ in range(6):
        g = None
        while g is None:
            g = sample_hand_grasp(cm, q0, fingers, rng)
        for joint in (0, 8):  # the index's and the ring finger's abduction
            u = g[7:].copy()
            for f in fingers:
                u[list(f.joints[1:])] += 0.05
            cmds = [g[7:].copy(), u.copy()]
            q = cm.exact_step(g, u).q_next
            for _ in range(15):
                u = np.clip(u + 0.02 * (np.arange(cm.n_robot) == joint), cm.lower, cm.upper)
                cmds.append(u)
                q = cm.exact_step(q, u).q_next
                q[7:] = np.clip(q[7:], cm.lower, cm.upper)
            world.set_plan_state(g)
            for a, b in zip(cmds[:-1], cmds[1:]):
                world.track(a, b, 0.05)
            world.track(cmds[-1], cmds[-1], 0.3)
            plan_yaw, mujoco_yaw = yaw(q[:7]), yaw(world.plan_state()[:7])
            if abs(plan_yaw) > 0.02:
                turned += 1
                assert np.sign(mujoco_yaw) == np.sign(plan_yaw), (plan_yaw, mujoco_yaw)
    assert turned >= 3
