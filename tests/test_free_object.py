"""The contact model is generic: a free rigid body in SE(3) pushed by a one-joint sphere arm."""

import numpy as np
import pytest

from factory.contact import ContactModel
from factory.contact.scene import Box, ContactParams, Inertial, Joint, Link, ObjectSpec, Pose, Robot, Scene, Sphere


@pytest.fixture(scope="module")
def sweeper():
    arm = Robot(
        name="sweeper",
        base=Pose(),
        links=(
            Link("base", Pose(), Inertial(1.0)),
            Link("arm", Pose(), Inertial(1.0, (0.15, 0, 0), (1e-3, 1e-2, 1e-2)), (Sphere((0.3, 0, 0), 0.05, 0.5),)),
        ),
        joints=(Joint("yaw", "base", "arm", "revolute", (0, 0, 1), -2.0, 2.0, kp=100.0),),
    )
    box = ObjectSpec("box", Box((0.1, 0.1, 0.1)), 0.5, (8e-4, 8e-4, 8e-4), 0.5, "free")
    scene = Scene(
        "sweeper", (arm,), box, None, ContactParams(h=0.05, gravity=(0, 0, 0), n_d=4, detection_tolerance=0.05)
    )
    return ContactModel(scene)


def _q(box_xyz, yaw_arm):
    return np.array([*box_xyz, 0.0, 0.0, 0.0, 1.0, yaw_arm])  # Pinocchio's free flyer: xyz + quat xyzw


def test_free_box_is_pushed_and_B_matches_finite_differences(sweeper):
    cm = sweeper
    assert (cm.nq, cm.nv, cm.n_robot) == (8, 7, 1)
    q = _q((0.32, 0.11, 0.0), 0.0)
    assert len(cm.detect(q)) == 1
    u = np.array([0.2])
    r = cm.smoothed_step(q, u)
    eps = 1e-5
    # B is the derivative of the tangent displacement at q: d/du log(q^-1 q+(u))
    fd = (
        cm.pm.difference(q, cm.smoothed_step(q, u + eps).q_next)
        - cm.pm.difference(q, cm.smoothed_step(q, u - eps).q_next)
    ) / (2 * eps)
    np.testing.assert_allclose(r.B[:, 0], fd, atol=1e-5)
    assert r.B[1, 0] > 0.01  # sweeping the sphere toward +y pushes the box toward +y
    for _ in range(5):
        q = cm.exact_step(q, np.minimum(q[7:] + 0.1, 2.0)).q_next
    assert q[1] > 0.13
    assert abs(np.linalg.norm(q[3:7]) - 1.0) < 1e-12


def test_free_box_quaternion_is_checked(sweeper):
    from factory.contact import InvalidInput

    q = _q((0.32, 0.11, 0.0), 0.0)
    q[3:7] = [0, 0, 0, 2.0]
    with pytest.raises(InvalidInput, match="quaternion"):
        sweeper.detect(q)


def test_gravity_pulls_a_free_object_down_in_any_orientation(sweeper):
    cm = sweeper.with_params(gravity=(0.0, 0.0, -9.8))
    for quat in ([0, 0, 0, 1], [np.sin(0.6), 0, 0, np.cos(0.6)], [0, np.sin(1.2), 0, np.cos(1.2)]):
        q = np.array([1.0, 1.0, 0.0, *quat, 0.0])  # far from the arm: no contact
        r = cm.exact_step(q, np.zeros(1))
        dz = r.q_next[2] - q[2]
        assert dz < 0 and np.allclose(r.q_next[:2], q[:2], atol=1e-12)
        np.testing.assert_allclose(r.q_next[3:7], q[3:7], atol=1e-12)  # no torque, no rotation
