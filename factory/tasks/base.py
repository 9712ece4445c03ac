"""What a task adds to its scene: goal, pose bounds, initial-state distribution, success test."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factory.scene import Scene


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi) (the one yaw wrap of the code base)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def unwrap_near(a, ref):
    """The angle equal to `a` modulo 2 pi that lies within pi of `ref` (continues an unwrapped yaw)."""
    return ref + wrap_angle(np.asarray(a) - ref)


@dataclass(frozen=True)
class Task:
    """A planar-object task (x, y, yaw) on a scene."""

    name: str
    scene: Scene
    goal: np.ndarray  # object pose [x, y, yaw]
    pose_lb: np.ndarray
    pose_ub: np.ndarray
    init_center: np.ndarray  # centre of the initial-position box (x, y)
    init_size: np.ndarray  # side lengths of that box
    init_yaw: float
    success_position: float  # m
    success_orientation: float  # rad
    data_dt: float  # recording step of demonstrations (s)
    action_horizon: int = 60  # h_a: actions a policy predicts per chunk (also the entropy lag)
    obs_horizon: int = 3  # h_o: states a policy observes
    # Grasp sampling (per actuated joint, planner order): each arm's first joint sweeps from
    # row[0] toward row[1] until it meets the object, its second joint then closes toward row[1],
    # the others are drawn in [row[0], row[1]]; `park` points every arm away from the object.
    grasp_sweeps: np.ndarray | None = None  # (n_robot, 2)
    park: np.ndarray | None = None  # (n_robot,)
    subgoal_lb: np.ndarray | None = None  # object-pose box that Contact-RRT samples subgoals in
    subgoal_ub: np.ndarray | None = None

    def progress_distance(self, pose) -> float:
        """The paper's weighted distance to the goal, D = |p_goal - p| + 0.2 |log(R' R_goal)|."""
        dp, dr = self.pose_errors(pose)
        return dp + 0.2 * dr

    def pose_errors(self, pose) -> tuple[float, float]:
        """Position error (m) and orientation error (rad) of an object pose to the goal."""
        pose = np.asarray(pose, dtype=float)
        return (float(np.linalg.norm(pose[:2] - self.goal[:2])), float(abs(wrap_angle(pose[2] - self.goal[2]))))

    def is_success(self, pose) -> bool:
        """Whether a pose meets the task's position and orientation thresholds."""
        dp, dr = self.pose_errors(pose)
        return dp < self.success_position and dr < self.success_orientation

    def within_bounds(self, pose) -> bool:
        """Whether the object's position lies in the task's pose bounds (yaw is unbounded)."""
        pose = np.asarray(pose, dtype=float)
        return bool(np.all(pose[:2] >= self.pose_lb[:2]) and np.all(pose[:2] <= self.pose_ub[:2]))

    def sample_object_pose(self, rng: np.random.Generator, size=None) -> np.ndarray:
        """A random initial object pose, uniform in the initial box (or a box of side lengths `size`)."""
        size = self.init_size if size is None else np.asarray(size, dtype=float)
        xy = self.init_center + (rng.random(2) - 0.5) * size
        return np.array([xy[0], xy[1], self.init_yaw])
