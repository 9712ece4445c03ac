"""What a task adds to its scene: goal, pose bounds, initial-state distribution, success test."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import numpy as np

from factory import se3
from factory.contact.scene import Box, Scene
from factory.errors import BadConfig
from factory.se3 import unwrap_near, wrap_angle

# The paper's data splits of a task that draws each demo's goal (JobSpec.split; see
# FreeObjectTask.sample_episode); None, where a split is optional, is the task's own rule.
Split = Literal["main", "adjustment", "adjustment-uniform"]
SPLITS: tuple[str, ...] = get_args(Split)


# Metadata of a field that only changes how a task looks: it stays out of the task's fingerprint
# (factory.data.provenance.fingerprint), so a new view setting changes no version's data identity.
VIEW_ONLY = {"fingerprint": False}


@dataclass(frozen=True)
class Camera:
    """Where the offscreen renderer looks from (MuJoCo's free camera). With `framing`
    "workspace" it looks at the object's pose bounds and the robots' bases from `elevation` and
    `azimuth`, from as far as takes them all in (factory.sim.render.workspace_camera), and
    `lookat` and `distance` are unused; with "fixed" it looks at `lookat` from `distance`."""

    lookat: tuple[float, float, float] = (0.55, 0.0, 0.3)
    distance: float = 2.6
    elevation: float = -60.0
    azimuth: float = 180.0
    framing: str = field(default="workspace", metadata=VIEW_ONLY)

    def __post_init__(self):
        if self.framing not in ("workspace", "fixed"):
            raise BadConfig(f"Camera.framing must be 'workspace' or 'fixed', got {self.framing!r}")


@dataclass(frozen=True)
class FingerHand:
    """A hand whose fingers regrasp the object, as data: each finger's joints (in the URDF's
    order), the finger sets one grasp may use, the open hand's joints, and overrides of the hand
    grasp sampler's settings (field name -> value). The planners build their regrasp strategy from
    it (factory.planning.regrasp.regrasp_of); a task never imports planner code."""

    groups: Mapping[str, tuple[str, ...]]
    finger_sets: tuple[tuple[str, ...], ...]
    open: tuple[float, ...]
    grasp: Mapping[str, Any] = field(default_factory=dict)
    # How a grasp's finger set is chosen: "draw", one set uniformly per sample; "first_that_closes",
    # the sets in a random order until one closes on the object where it lies (a cube off the
    # palm's centre is out of reach of some fingers, and a set that cannot close is a wasted grasp).
    set_choice: str = "draw"

    def __post_init__(self):
        if self.set_choice not in ("draw", "first_that_closes"):
            raise BadConfig(f"FingerHand.set_choice must be 'draw' or 'first_that_closes', got {self.set_choice!r}")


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
    # PlanContact's weights on the object's tangent coordinates (m, m, rad for the planar object).
    # Position weighs 10x: with the paper's unweighted loss the yaw error (pi at the start)
    # dominates, the cylinder drifts to the pose bounds and grasps stop reaching it (measured on
    # 8 seeds: 3 of 8 greedy plans reach the goal at W = 1, 8 of 8 at 10).
    contact_weights: tuple[float, ...] = (10.0, 10.0, 1.0)
    # How a planner regrasps: None, the arms' sweep sampler and transit planner configured by the
    # planner's own settings; a FingerHand, the fingers' (factory.planning.regrasp.regrasp_of).
    regrasp: FingerHand | None = None
    # The task's own settings for a planner, as data: planner name -> overrides of the registry's
    # default settings (field name -> value, nested for nested settings; factory.registry.overridden).
    # A job that gives its own settings replaces them; a planner not named runs with the defaults.
    planner_settings: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    entropy_cell_size: float = 0.05  # m, side of the xy cells of the velocity entropy
    pose_layout: str = "x, y, yaw unwrapped"  # the columns of an object pose, as the manifest states them
    camera: Camera = field(default_factory=Camera)
    upright: bool = True  # the object must stay upright (RolloutConfig.max_tilt): a cylinder, not a cube
    # Planned states must keep at least this many of the object's contact points within
    # `support_gap` of a robot box below it (the palm); 0: no such rule. The quasi-dynamic model
    # lets an unsupported object sink only slowly (its regularised mass is large next to its
    # weight), so without the rule a plan may turn the cube in the air where MuJoCo drops it.
    support_points: int = 0
    support_gap: float = 0.003  # m
    # s: a closed-loop evaluation episode's time limit (factory/sim/evaluation.py). IiwaBimanual's greedy
    # demos take 68 s (median) and 106 s (longest): 300 s leaves them more than 2.5 times that.
    eval_time_limit: float = 300.0

    @property
    def pose_size(self) -> int:
        """Numbers in an object pose (3 here: x, y, yaw)."""
        return len(self.goal)

    def planar(self, poses) -> np.ndarray:
        """(x, y, yaw) of a trajectory of object poses, yaw continuous: what the entropy measures
        and the dashboard's top views read."""
        return np.asarray(poses, dtype=float)[..., :3]

    def continue_pose(self, pose, ref) -> np.ndarray:
        """`pose` written on the same branch as `ref` (here: the yaw within pi of ref's)."""
        q = np.array(pose, dtype=float)
        q[2] = unwrap_near(q[2], ref[2])
        return q

    def normalized(self, poses) -> np.ndarray:
        """Poses made valid after interpolation (planar poses need nothing)."""
        return np.asarray(poses, dtype=float)

    def continue_trajectory(self, poses, ref) -> np.ndarray:
        """A sampled trajectory of poses made continuous and started on `ref`'s branch."""
        poses = np.asarray(poses, dtype=float)
        yaw = np.unwrap(poses[:, 2])
        yaw += 2 * np.pi * np.round((ref[2] - yaw[0]) / (2 * np.pi))
        return np.column_stack([poses[:, :2], yaw])

    def sample_goal(self, rng: np.random.Generator) -> np.ndarray:
        """This demo's goal: the task's fixed goal (nothing is drawn)."""
        return self.goal

    def sample_episode(self, rng: np.random.Generator, split: Split) -> tuple[np.ndarray, np.ndarray]:
        """A demo's start object pose and goal under a data split: only tasks that draw each
        demo's goal have splits."""
        raise BadConfig(f"task {self.name} draws no per-demo goal, so it has no data split {split!r}")

    def sample_subgoal(self, rng: np.random.Generator) -> np.ndarray:
        """A Contact-RRT subgoal: uniform in the subgoal box."""
        assert self.subgoal_lb is not None and self.subgoal_ub is not None, f"task {self.name} has no subgoal box"
        return rng.uniform(self.subgoal_lb, self.subgoal_ub)

    def progress_distance(self, pose) -> float:
        """The paper's weighted distance to the goal, D = |p_goal - p| + 0.2 |log(R' R_goal)|."""
        dp, dr = self.pose_errors(pose)
        return dp + 0.2 * dr

    def pose_errors(self, pose, goal=None) -> tuple[float, float]:
        """Position error (m) and orientation error (rad) of an object pose to the goal (the
        task's own unless one is given: an episode's drawn goal)."""
        pose = np.asarray(pose, dtype=float)
        g = self.goal if goal is None else np.asarray(goal, dtype=float)
        return (float(np.linalg.norm(pose[:2] - g[:2])), float(abs(wrap_angle(pose[2] - g[2]))))

    def is_success(self, pose, goal=None) -> bool:
        """Whether a pose meets the task's position and orientation thresholds (to `goal`, else the task's)."""
        dp, dr = self.pose_errors(pose, goal)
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


@dataclass(frozen=True)
class FreeObjectTask(Task):
    """A task on an object free in SE(3): poses are [x, y, z, qx, qy, qz, qw] (factory.se3).

    pose_lb / pose_ub bound the position (x, y, z); the initial pose is the resting pose
    `init_pose` moved by a uniform offset in the xy box `init_size` and turned about the vertical
    by a uniform angle within +-init_yaw; subgoals have positions uniform in
    [subgoal_lb, subgoal_ub][:3] and roll, pitch, yaw (extrinsic xyz) uniform in [...][3:6].
    """

    init_pose: np.ndarray | None = None
    # The paper's D = |dp| + 0.2 |dr| puts 1 rad on a par with 0.2 m: position weighs 5x.
    contact_weights: tuple[float, ...] = (5.0, 5.0, 5.0, 1.0, 1.0, 1.0)
    goal_sampler: str | None = None  # a name in factory.se3.GOAL_SAMPLERS; None: the fixed goal
    pose_layout: str = "x, y, z, qx, qy, qz, qw; quaternion sign continuous along a demo"

    def __post_init__(self):
        se3.check_pose(self.goal)
        if self.goal_sampler is not None and self.goal_sampler not in se3.GOAL_SAMPLERS:
            raise BadConfig(f"unknown goal sampler {self.goal_sampler!r}; known: {', '.join(se3.GOAL_SAMPLERS)}")

    @property
    def half_sizes(self) -> np.ndarray:
        """Half side lengths of the box-shaped object (the cube's 3 cm)."""
        shape = self.scene.obj.shape
        assert isinstance(shape, Box), f"task {self.name}: the object is not a box"
        return np.asarray(shape.size, dtype=float) / 2

    def _resting_position(self, xy=None) -> np.ndarray:
        """The object's centre resting face-down (unturned) on the palm at `xy` (init_pose's when
        None, the palm's centre): the palm's top is init_pose's height less the half height, and
        se3.resting_pose lifts a turned object from here to the height its orientation needs."""
        assert self.init_pose is not None, f"task {self.name} has no initial pose"
        x, y = self.init_pose[:2] if xy is None else xy
        return np.array([x, y, self.init_pose[2]], dtype=float)

    def sample_goal(self, rng: np.random.Generator) -> np.ndarray:
        """The fixed goal, or one drawn by the task's goal sampler at the goal's xy, resting on the
        palm at the height its orientation needs (an edge or a corner down stands higher)."""
        if self.goal_sampler is None:
            return self.goal
        sampler = se3.GOAL_SAMPLERS[self.goal_sampler]
        return sampler(self._resting_position(self.goal[:2]), rng, half_sizes=self.half_sizes)

    def sample_episode(self, rng: np.random.Generator, split: Split) -> tuple[np.ndarray, np.ndarray]:
        """A demo's start object pose and goal under one of the paper's data splits (the factory's
        own rule, split None, is sample_object_pose and then sample_goal, with the robot drawn in
        between: factory.sim.demo.make_demo keeps that order). Every pose rests on the palm at the
        height its orientation needs; starts lie around the palm's centre (init_pose's xy), goals
        at the task goal's xy (the same place on the AllegroHand tasks).

        - main: the cube at a uniformly random canonical orientation, turned within +-45 degrees
          of yaw and moved within +-3 cm in x and y of the palm's centre; the goal from the task's
          own sampler (Easy: canonical within 45 degrees of yaw; Hard: uniform).
        - adjustment: a uniformly random goal; the start is the canonical orientation nearest to
          it, face-down at the palm's centre within the initial box (init_size). The start is the
          goal's nearest canonical orientation and the angle between them at most the covering
          radius of the cube group (62.8 degrees), its density growing toward it (uniform goals).
        - adjustment-uniform: a uniformly random canonical start (palm centre, init_size box); the
          goal is the start turned by an angle uniform in [0, 63 degrees] about a uniformly random
          axis: small turns as common as large ones, and 15.6 % of the goals lie nearer another
          canonical orientation than the start (se3.adjustment_uniform_episode).
        """
        if self.goal_sampler is None:
            return super().sample_episode(rng, split)
        centre = self._resting_position()
        half = self.half_sizes
        if split == "main":
            return se3.main_start(centre, rng, half), self.sample_goal(rng)
        if split == "adjustment":
            return se3.adjustment_episode(centre, rng, half, self.init_size)
        if split == "adjustment-uniform":
            return se3.adjustment_uniform_episode(centre, rng, half, self.init_size)
        raise BadConfig(f"unknown data split {split!r}; known: {', '.join(SPLITS)}")

    def pose_errors(self, pose, goal=None) -> tuple[float, float]:
        return se3.pose_errors(pose, self.goal if goal is None else goal)

    def within_bounds(self, pose) -> bool:
        p = np.asarray(pose, dtype=float)[:3]
        return bool(np.all(p >= self.pose_lb[:3]) and np.all(p <= self.pose_ub[:3]))

    def sample_object_pose(self, rng: np.random.Generator, size=None) -> np.ndarray:
        assert self.init_pose is not None, f"task {self.name} has no initial pose"
        size = self.init_size if size is None else np.asarray(size, dtype=float)
        base = se3.check_pose(self.init_pose)
        xy = base[:2] + (rng.random(2) - 0.5) * size
        turn = rng.uniform(-self.init_yaw, self.init_yaw) if self.init_yaw > 0 else 0.0
        return se3.yaw_goal(np.array([xy[0], xy[1], *base[2:]]), turn)

    def planar(self, poses) -> np.ndarray:
        p = np.asarray(poses, dtype=float).reshape(-1, 7)
        view = np.array([se3.planar_view(x) for x in p])
        if len(view):
            view[:, 2] = np.unwrap(view[:, 2])
        return view.reshape(np.shape(poses)[:-1] + (3,))

    def continue_pose(self, pose, ref) -> np.ndarray:
        """The quaternion's sign chosen on ref's side (q and -q are the same rotation)."""
        q = np.array(pose, dtype=float)
        if float(q[3:7] @ np.asarray(ref, dtype=float)[3:7]) < 0:
            q[3:7] = -q[3:7]
        return q

    def normalized(self, poses) -> np.ndarray:
        """Unit quaternions again (a linear interpolation between planned poses shortens them)."""
        out = np.array(poses, dtype=float)
        out[..., 3:7] /= np.linalg.norm(out[..., 3:7], axis=-1, keepdims=True)
        return out

    def continue_trajectory(self, poses, ref) -> np.ndarray:
        out = np.array(poses, dtype=float)
        prev = np.asarray(ref, dtype=float)
        for i in range(len(out)):
            out[i] = prev = self.continue_pose(out[i], prev)
        return out

    def sample_subgoal(self, rng: np.random.Generator) -> np.ndarray:
        assert self.subgoal_lb is not None and self.subgoal_ub is not None, f"task {self.name} has no subgoal box"
        x = rng.uniform(self.subgoal_lb, self.subgoal_ub)
        return se3.with_rotation(x[:3], se3.Rotation.from_euler("xyz", x[3:6]))
