"""SE(3) poses of a free object: errors, yaw, the 24 canonical cube orientations, goal samplers."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factory.se3 import (
    BadPose,
    canonical_rotations,
    easy_goal,
    hard_goal,
    planar_view,
    pose_errors,
    progress_distance,
    with_rotation,
    yaw,
    yaw_goal,
)

REST = np.array([0.05, 0.0, 0.14, 0.0, 0.0, 0.0, 1.0])


def test_errors_and_the_weighted_distance():
    assert pose_errors(REST, REST) == (0.0, 0.0)
    turned = yaw_goal(REST)
    dp, dr = pose_errors(REST, turned)
    assert dp == 0.0 and dr == pytest.approx(np.pi)
    moved = REST.copy()
    moved[:3] += [0.03, 0.04, 0.0]
    assert progress_distance(moved, turned) == pytest.approx(0.05 + 0.2 * np.pi)


def test_yaw_of_a_turned_pose_and_the_planar_view():
    for a in (-3.0, -1.0, 0.0, 0.5, 3.1):
        p = with_rotation(REST[:3], Rotation.from_euler("z", a))
        assert yaw(p) == pytest.approx(a)
        np.testing.assert_allclose(planar_view(p), [REST[0], REST[1], a], atol=1e-12)
    assert abs(yaw(yaw_goal(REST))) == pytest.approx(np.pi)


def test_the_24_canonical_orientations_cover_so3_within_63_degrees():
    canon = canonical_rotations()
    assert len(canon) == 24 and canon[0].magnitude() == pytest.approx(0.0)
    for r in canon:  # each maps the cube's axes onto its axes
        m = np.abs(r.as_matrix())
        assert np.allclose(np.sort(m, axis=1), [[0, 0, 1]] * 3, atol=1e-9)
    rng = np.random.default_rng(0)
    samples = Rotation.random(2000, rng=rng)
    worst = max(min((c.inv() * samples[i]).magnitude() for c in canon) for i in range(len(samples)))
    assert np.deg2rad(55) < worst < np.deg2rad(63)


def test_goal_samplers():
    rng = np.random.default_rng(1)
    canon = canonical_rotations()
    for _ in range(50):
        g = easy_goal(REST[:3], rng)
        r = Rotation.from_quat(g[3:])
        # a canonical orientation turned about the vertical by at most 45 degrees
        assert min((Rotation.from_euler("z", -yaw_about(r, c)) * r * c.inv()).magnitude() for c in canon) < 1e-6
    a, b = hard_goal(REST[:3], np.random.default_rng(7)), hard_goal(REST[:3], np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    assert np.linalg.norm(a[3:]) == pytest.approx(1.0)


def yaw_about(r, c):
    """The vertical turn that takes canonical orientation c to r, if there is one (else nonsense)."""
    m = (r * c.inv()).as_matrix()
    a = np.arctan2(m[1, 0], m[0, 0])
    return a if abs(a) <= np.pi / 4 + 1e-9 else 10.0


@pytest.mark.parametrize(
    ("pose", "message"),
    [
        ([0, 0, 0, 0, 0, 0, 2.0], "must be unit"),
        ([0, 0, 0, 1.0], "shape"),
        ([0, 0, np.nan, 0, 0, 0, 1.0], "finite"),
    ],
)
def test_bad_poses_are_refused_with_the_reason(pose, message):
    with pytest.raises(BadPose, match=message):
        pose_errors(pose, REST)
