"""What the network sees of an object pose: one layout per kind of task, chosen by the pose size.

A dataset stores object poses as its task writes them: (x, y, yaw unwrapped) for a planar object,
[x, y, z, qx, qy, qz, qw] for a free one (factory/se3.py). The policy's inputs are features of
those poses, and everything that reads a pose in the trainer (the observation, the goal, the
normaliser's ranges, the rule that joins chunks into runs) goes through the layout here:

- `planar`: the pose itself, the goal itself (the condition encoder adds its offset from the
  current pose); IiwaBimanual's inputs, unchanged since format 3.
- `se3`: the position and the rotation matrix (the homogeneous transform without its last row:
  12 numbers, continuous, and the same for q and -q), and the goal as the transform from the
  current pose to the goal expressed in the current frame, T_cur^-1 T_goal (12 numbers), so a
  goal means "this much further" wherever the cube is. Rotation entries lie in [-1, 1] and are not
  rescaled by the range of a few demos; positions are min-max scaled as before.

Pure functions over arrays; the layout's name is recorded in every checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (x, y, z, w) -> (..., 3, 3) rotation matrices (even in q: q and -q agree)."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    return np.stack(
        [
            np.stack([1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)], -1),
            np.stack([2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)], -1),
            np.stack([2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)], -1),
        ],
        -2,
    )


def rotation_angle(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """Angle (rad, in [0, pi]) of the rotation between unit quaternions, whatever their signs."""
    d = np.abs(np.sum(np.asarray(qa, np.float64) * np.asarray(qb, np.float64), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


@dataclass(frozen=True)
class PoseFeatures:
    """A pose layout: how many numbers a stored pose has and what the network gets from it."""

    name: str
    pose_dim: int  # numbers of a stored object pose
    feature_dim: int  # numbers of the object's part of an observed state
    goal_dim: int  # numbers of the goal input
    # The condition encoder also sees goal - current pose (meaningful where the goal is absolute
    # and shares the observation's coordinates: the planar layout).
    goal_offset: bool

    def state_features(self, states: np.ndarray) -> np.ndarray:
        """(..., pose_dim + n) stored states -> (..., feature_dim + n) network states."""
        if self.name == "planar":
            return states
        s = np.asarray(states)
        r = quat_to_matrix(s[..., 3:7]).reshape(s.shape[:-1] + (9,))
        return np.concatenate([s[..., :3], r, s[..., 7:]], axis=-1).astype(s.dtype, copy=False)

    def goal_features(self, goal: np.ndarray, current: np.ndarray) -> np.ndarray:
        """(B, pose_dim) goal poses seen from (B, pose_dim) current poses -> (B, goal_dim)."""
        if self.name == "planar":
            return goal
        g, c = np.asarray(goal), np.asarray(current)
        rc, rg = quat_to_matrix(c[..., 3:7]), quat_to_matrix(g[..., 3:7])
        rct = np.swapaxes(rc, -1, -2)
        p = np.einsum("...ij,...j->...i", rct, g[..., :3] - c[..., :3])
        r = (rct @ rg).reshape(g.shape[:-1] + (9,))
        return np.concatenate([p, r], axis=-1).astype(g.dtype, copy=False)

    def continues(self, last: np.ndarray, first: np.ndarray, tol) -> bool:
        """Whether a chunk starting at `first` continues one that ended at `last` (RunTolerance:
        position, orientation `yaw` (for SE(3) the rotation angle), largest joint)."""
        if self.name == "planar":
            d = np.abs(first - last)
            return bool(np.linalg.norm(d[:2]) <= tol.position and d[2] <= tol.yaw and d[3:].max() <= tol.joints)
        dp = float(np.linalg.norm(first[:3] - last[:3]))
        da = float(rotation_angle(first[3:7], last[3:7]))
        dq = float(np.abs(first[7:] - last[7:]).max()) if len(first) > 7 else 0.0
        return dp <= tol.position and da <= tol.yaw and dq <= tol.joints

    def ranges(
        self, pose_lo: np.ndarray, pose_hi: np.ndarray, q_lo: np.ndarray, q_hi: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(state lo, state hi, goal lo, goal hi) of the normaliser from the stored ranges."""
        pose_lo, pose_hi = np.asarray(pose_lo, np.float64), np.asarray(pose_hi, np.float64)
        q_lo, q_hi = np.asarray(q_lo, np.float64), np.asarray(q_hi, np.float64)
        if self.name == "planar":
            return np.r_[pose_lo, q_lo], np.r_[pose_hi, q_hi], pose_lo, pose_hi
        ones = np.ones(9)
        # A relative position is a difference of two positions, turned: its size is at most the
        # widest side of the position box, along any axis.
        span = float(np.max(pose_hi[:3] - pose_lo[:3]))
        return (
            np.r_[pose_lo[:3], -ones, q_lo],
            np.r_[pose_hi[:3], ones, q_hi],
            np.r_[-span * np.ones(3), -ones],
            np.r_[span * np.ones(3), ones],
        )


PLANAR = PoseFeatures("planar", 3, 3, 3, True)
SE3 = PoseFeatures("se3", 7, 12, 12, False)
LAYOUTS = {f.name: f for f in (PLANAR, SE3)}


def for_pose_dim(pose_dim: int) -> PoseFeatures:
    """The layout of stored poses of `pose_dim` numbers."""
    for f in LAYOUTS.values():
        if f.pose_dim == pose_dim:
            return f
    raise ValueError(f"no pose layout has {pose_dim} numbers per pose (known: 3 planar, 7 SE(3))")


def by_name(name: str) -> PoseFeatures:
    if name not in LAYOUTS:
        raise ValueError(f"unknown pose layout {name!r}; known: {', '.join(LAYOUTS)}")
    return LAYOUTS[name]
