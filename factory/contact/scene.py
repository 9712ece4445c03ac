"""A task's scene written once: geometry, masses, friction, limits and gains as plain dataclasses.

Both simulators are compiled from these objects (`factory.contact.planning_model` for Pinocchio,
`factory.sim.mujoco_model` for MuJoCo), so nothing is copied by hand between them.
Poses follow the SDF convention: a link's pose is given in its robot's model frame at the zero
configuration, as (xyz, rpy) with R = Rz(yaw) Ry(pitch) Rx(roll); a joint sits at its child
link's origin and its axis is given in the model frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from factory.errors import BadConfig, require_positive


def rpy_to_matrix(rpy) -> np.ndarray:
    """Rotation matrix of extrinsic roll-pitch-yaw angles (R = Rz Ry Rx)."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def matrix_to_rpy(R: np.ndarray) -> tuple[float, float, float]:
    """Roll-pitch-yaw angles of a rotation matrix (the inverse of rpy_to_matrix)."""
    import warnings

    import scipy.spatial.transform as tf

    with warnings.catch_warnings():  # at pitch = +-pi/2 any split of roll and yaw is the same matrix
        warnings.simplefilter("ignore", UserWarning)
        r, p, y = tf.Rotation.from_matrix(R).as_euler("xyz")
    return float(r), float(p), float(y)


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix."""
    import scipy.spatial.transform as tf

    x, y, z, w = tf.Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


@dataclass(frozen=True)
class Pose:
    """A rigid transform as translation and roll-pitch-yaw."""

    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def matrix(self) -> np.ndarray:
        """4x4 homogeneous matrix."""
        T = np.eye(4)
        T[:3, :3] = rpy_to_matrix(self.rpy)
        T[:3, 3] = self.xyz
        return T


@dataclass(frozen=True)
class Inertial:
    """Mass, centre of mass (link frame) and principal inertia about it, along principal axes
    that are the link's axes turned by `axes_rpy`."""

    mass: float
    com: tuple[float, float, float] = (0.0, 0.0, 0.0)
    diag: tuple[float, float, float] = (1e-4, 1e-4, 1e-4)
    axes_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def tensor(self) -> np.ndarray:
        """The 3x3 inertia about the centre of mass in the link frame."""
        if not any(self.axes_rpy):
            return np.diag(np.asarray(self.diag, float))
        R = rpy_to_matrix(self.axes_rpy)
        return R @ np.diag(np.asarray(self.diag, float)) @ R.T


@dataclass(frozen=True)
class Sphere:
    """A collision sphere fixed to a link, centre in the link frame."""

    center: tuple[float, float, float]
    radius: float
    friction: float = 0.5


@dataclass(frozen=True)
class BoxGeom:
    """A collision box fixed to a link, axis-aligned in the link frame: centre and full sides.

    The contact model meets it with the object's `contact_points` (point-box distances), so a
    flat face under a box-shaped object gives one contact per corner, not one for the face."""

    center: tuple[float, float, float]
    size: tuple[float, float, float]
    friction: float = 0.5


@dataclass(frozen=True)
class Link:
    """A rigid link: its pose in the model frame at q = 0, inertia, collision spheres and boxes."""

    name: str
    pose: Pose
    inertial: Inertial
    spheres: tuple[Sphere, ...] = ()
    boxes: tuple[BoxGeom, ...] = ()


@dataclass(frozen=True)
class Joint:
    """A joint between two links: revolute (actuated, with limits and stiffness) or fixed."""

    name: str
    parent: str
    child: str
    kind: Literal["revolute", "fixed"] = "revolute"
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)  # model frame
    lower: float = 0.0
    upper: float = 0.0
    kp: float = 0.0  # joint-space stiffness K_a of the planner = position-actuator gain in MuJoCo
    # Largest joint torque (N m; a URDF's <limit effort>, 0 where it states none). MuJoCo caps
    # the joint's actuator at it only with SimParams.actuator_force_limits; 0 or inf: no cap.
    effort: float = 300.0


@dataclass(frozen=True)
class Robot:
    """A fixed-base robot: a tree of links rooted at `links[0]`, welded to the world at `base`."""

    name: str
    base: Pose
    links: tuple[Link, ...]
    joints: tuple[Joint, ...]

    def actuated(self) -> list[Joint]:
        """The revolute joints in tree order."""
        return [j for j in self.ordered_joints() if j.kind == "revolute"]

    def ordered_joints(self) -> list[Joint]:
        """Joints in their given order, except that a joint whose parent link is not placed yet
        waits until it is (so a chain or a tree listed finger by finger keeps its order)."""
        order, known = [], {self.links[0].name}
        pending = list(self.joints)
        while pending:
            ready = next((j for j in pending if j.parent in known), None)
            if ready is None:
                raise BadConfig(f"robot {self.name}: joints {[j.name for j in pending]} are not connected")
            order.append(ready)
            known.add(ready.child)
            pending.remove(ready)
        return order

    def link(self, name: str) -> Link:
        """The link called `name`."""
        for link in self.links:
            if link.name == name:
                return link
        raise KeyError(f"robot {self.name} has no link {name!r}")


@dataclass(frozen=True)
class Cylinder:
    """A solid cylinder along the object's local z axis."""

    radius: float
    height: float


@dataclass(frozen=True)
class Box:
    """A solid box with the given full side lengths."""

    size: tuple[float, float, float]


@dataclass(frozen=True)
class ObjectSpec:
    """The manipuland: a rigid shape that is either planar (x, y, yaw) or a free body in SE(3)."""

    name: str
    shape: Cylinder | Box
    mass: float
    inertia_diag: tuple[float, float, float]
    friction: float
    motion: Literal["planar", "free"]
    plane_height: float = 0.0  # planar objects: height of the object frame above the world origin
    # Viscous damping (N s/m) of the object's translation, in MuJoCo only: the quasi-dynamic
    # planner has no object momentum, and this stops a pushed object when pushing stops without
    # the Coulomb support friction that the planner does not model either. Rotation is left
    # undamped (measured: damping it too makes the executed yaw fall further behind the plan).
    damping: float = 0.0
    rotational_damping: float = 0.0  # N m s/rad on the object's rotation, in MuJoCo only
    # Points in the object frame (a box's corners) that the contact model meets with robot boxes.
    contact_points: tuple[tuple[float, float, float], ...] = ()


@dataclass(frozen=True)
class Table:
    """A static horizontal slab the object rests on (used by the second-order simulator)."""

    top_height: float
    size: tuple[float, float] = (3.0, 3.0)
    friction: float = 0.1


@dataclass(frozen=True)
class ContactParams:
    """Parameters of the quasi-dynamic contact model."""

    h: float = 0.05  # time step of one planning step (s)
    kappa: float = 100.0  # log-barrier weight; multiplies the cost, so larger is less smooth
    detection_tolerance: float = 0.2  # pairs closer than this (m) enter the model
    n_d: int = 2  # friction-pyramid rays per contact
    mass_scale: float = 5.0  # object-mass regulariser scale (see contact.model.object_mass_matrix)
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.8)

    def __post_init__(self):
        require_positive(self, "h", "kappa", "detection_tolerance", "n_d", "mass_scale")
        if len(self.gravity) != 3:
            raise BadConfig(f"ContactParams.gravity must have 3 components, got {self.gravity}")


@dataclass(frozen=True)
class SimParams:
    """Settings of the second-order execution simulator (MuJoCo) that the planner has no part in."""

    timestep: float = 0.002  # s; stable for stiff position control of these arms
    # > 1 makes MuJoCo's (soft) friction stiffer, so a squeezed contact sticks instead of creeping
    # the way the planner's rigid Coulomb contact cannot; MuJoCo advises it with elliptic cones.
    impratio: float = 1.0
    # Contact softness (time constant s, damping ratio) on every geom; MuJoCo's default is
    # (0.02, 1); a time constant below 2 timesteps is clamped by MuJoCo.
    solref: tuple[float, float] = (0.02, 1.0)
    # Torque limits on the position actuators (MuJoCo's forcerange): off, a servo pushes with
    # kp times its error whatever that takes (kp = 100 N m/rad and a 0.08 rad lag is 8 N m).
    # On, each actuator is capped at its joint's `effort` (the URDF's), or at
    # `actuator_force_limit` N m for every actuated joint when that is set (a URDF that states
    # more than the real motors give); a joint without a stated effort stays uncapped.
    actuator_force_limits: bool = False
    actuator_force_limit: float | None = None

    def __post_init__(self):
        if not self.timestep > 0 or not self.impratio >= 1.0:
            raise BadConfig("need timestep > 0 and impratio >= 1")
        if self.actuator_force_limit is not None:
            if not self.actuator_force_limits:
                raise BadConfig("actuator_force_limit needs actuator_force_limits=True")
            if not self.actuator_force_limit > 0:
                raise BadConfig(f"actuator_force_limit must be positive, got {self.actuator_force_limit}")

    def force_limit(self, effort: float) -> float | None:
        """The torque cap (N m) on the actuator of a joint with this effort, None for none."""
        if not self.actuator_force_limits:
            return None
        if self.actuator_force_limit is not None:
            return float(self.actuator_force_limit)
        return float(effort) if 0.0 < effort < float("inf") else None


@dataclass(frozen=True)
class Scene:
    """Everything both simulators need about one task's world."""

    name: str
    robots: tuple[Robot, ...]
    obj: ObjectSpec
    table: Table | None
    contact: ContactParams = field(default_factory=ContactParams)
    self_collision: bool = True  # pairs between non-adjacent bodies of the same robot
    sim: SimParams = field(default_factory=SimParams)

    def actuated_joints(self) -> list[tuple[Robot, Joint]]:
        """All actuated joints, robot by robot, in the order of the robot block of q."""
        return [(r, j) for r in self.robots for j in r.actuated()]

    @property
    def n_robot(self) -> int:
        """Number of actuated robot joints."""
        return len(self.actuated_joints())

    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper limits of the robot block of q."""
        js = [j for _, j in self.actuated_joints()]
        return np.array([j.lower for j in js]), np.array([j.upper for j in js])

    def kp(self) -> np.ndarray:
        """Joint stiffness K_a of the robot block."""
        return np.array([j.kp for _, j in self.actuated_joints()])

    def joint_names(self) -> list[str]:
        """Names `robot/joint` of the robot block of q."""
        return [f"{r.name}/{j.name}" for r, j in self.actuated_joints()]


def link_frames(robot: Robot) -> dict[str, np.ndarray]:
    """Pose (4x4) of every link in the robot's model frame at q = 0."""
    return {link.name: link.pose.matrix() for link in robot.links}


def relative(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """Pose of frame b expressed in frame a."""
    return np.linalg.inv(T_a) @ T_b


def sphere_name(robot: Robot, link: Link, k: int) -> str:
    """The name both simulators give the k-th collision sphere of a link."""
    return f"{robot.name}/{link.name}/{k}"


def sphere_names(scene: Scene) -> list[str]:
    """Names of all robot collision spheres, robot by robot and link by link (the planner's order)."""
    return [sphere_name(r, link, k) for r in scene.robots for link in r.links for k in range(len(link.spheres))]
