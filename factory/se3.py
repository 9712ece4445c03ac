"""Poses of a free object in SE(3): the planner's [x, y, z, qx, qy, qz, qw] (Pinocchio's order),
errors with the paper's weighting, yaw, and the goal samplers of the AllegroHand tasks.

Pure functions over arrays; quaternions are unit and scalar-last (x, y, z, w) throughout.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from factory.errors import FactoryError


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi) (the one yaw wrap of the code base)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def unwrap_near(a, ref):
    """The angle equal to `a` modulo 2 pi that lies within pi of `ref` (continues an unwrapped yaw)."""
    return ref + wrap_angle(np.asarray(a) - ref)


ROTATION_WEIGHT = 0.2  # D = |p_goal - p| + 0.2 |log(R' R_goal)| (the paper's progress distance)
UNIT_TOLERANCE = 1e-6


class BadPose(FactoryError, ValueError):
    """A pose that is not [x, y, z, qx, qy, qz, qw] with a unit quaternion."""


def check_pose(pose) -> np.ndarray:
    """`pose` as a float array of 7, or BadPose naming what is wrong."""
    p = np.asarray(pose, dtype=float)
    if p.shape != (7,):
        raise BadPose(f"a pose is [x, y, z, qx, qy, qz, qw], got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise BadPose(f"a pose must be finite, got {p.tolist()}")
    norm = float(np.linalg.norm(p[3:]))
    if abs(norm - 1.0) > UNIT_TOLERANCE:
        raise BadPose(f"the quaternion of a pose must be unit, got norm {norm:.6f}")
    return p


def rotation(pose) -> Rotation:
    return Rotation.from_quat(check_pose(pose)[3:])


def pose_errors(pose, goal) -> tuple[float, float]:
    """Position error (m) and rotation angle to the goal (rad, in [0, pi])."""
    p, g = check_pose(pose), check_pose(goal)
    angle = (Rotation.from_quat(p[3:]).inv() * Rotation.from_quat(g[3:])).magnitude()
    return float(np.linalg.norm(g[:3] - p[:3])), float(angle)


def progress_distance(pose, goal) -> float:
    """The paper's weighted distance D = |p_goal - p| + 0.2 |log(R' R_goal)|."""
    dp, dr = pose_errors(pose, goal)
    return dp + ROTATION_WEIGHT * dr


def yaw(pose) -> float:
    """Heading of the object's x axis projected on the horizontal plane (rad, in [-pi, pi))."""
    x = rotation(pose).apply([1.0, 0.0, 0.0])
    return float(wrap_angle(np.arctan2(x[1], x[0])))


def planar_view(pose) -> np.ndarray:
    """[x, y, yaw]: what the entropy measures read of a free object, as of a planar one."""
    p = check_pose(pose)
    return np.array([p[0], p[1], yaw(p)])


def with_rotation(position, rot: Rotation) -> np.ndarray:
    return np.concatenate([np.asarray(position, float), rot.as_quat()])


def canonical_rotations() -> list[Rotation]:
    """The 24 rotations that map a cube's faces onto faces (the octahedral group), identity first."""
    rots = Rotation.create_group("O")
    order = np.argsort([r.magnitude() for r in rots], kind="stable")
    return [rots[int(i)] for i in order]


def yaw_goal(start, turn: float = np.pi) -> np.ndarray:
    """The start pose turned by `turn` about the vertical axis, in place (AllegroHand-Yaw)."""
    p = check_pose(start)
    return with_rotation(p[:3], Rotation.from_euler("z", turn) * Rotation.from_quat(p[3:]))


def easy_goal(position, rng: np.random.Generator, max_yaw: float = np.pi / 4) -> np.ndarray:
    """A canonical orientation turned by a random yaw within +-max_yaw (AllegroHand-Easy)."""
    canon = canonical_rotations()
    r = canon[int(rng.integers(len(canon)))]
    return with_rotation(position, Rotation.from_euler("z", rng.uniform(-max_yaw, max_yaw)) * r)


def hard_goal(position, rng: np.random.Generator) -> np.ndarray:
    """A uniformly random orientation (AllegroHand-Hard)."""
    return with_rotation(position, Rotation.random(rng=rng))


# The per-demo goal samplers of the AllegroHand tasks, by name: (goal position, rng) -> pose.
GOAL_SAMPLERS = {"easy": easy_goal, "hard": hard_goal}
