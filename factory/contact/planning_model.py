"""Compile a Scene into the planner's Pinocchio model, with its collision spheres and contact pairs.

Configuration layout: q = [object block, robot block]. A planar object is three joints
(PX, PY, RZ: q_obj = [x, y, yaw]); a free object is one free-flyer (q_obj = [xyz, quat xyzw],
v_obj = [linear, angular] in the object frame). The robot block holds the actuated joints robot
by robot in `Scene.actuated_joints()` order. Links joined by fixed joints are merged into the
moving body that carries them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from factory.contact.batch_kinematics import compile_kinematics, positions_many
from factory.contact.scene import Inertial, Scene, link_frames, relative, sphere_name
from factory.errors import BadConfig


@dataclass(frozen=True)
class SphereTable:
    """All robot collision spheres as arrays (S entries)."""

    joint: np.ndarray  # Pinocchio joint id carrying each sphere
    local: np.ndarray  # (S, 3) centre in that joint's frame
    radius: np.ndarray  # (S,)
    friction: np.ndarray  # (S,)
    robot: np.ndarray  # (S,) index of the robot
    names: tuple[str, ...]


@dataclass(frozen=True)
class BoxTable:
    """All robot collision boxes as arrays (K entries); each box's frame is its joint's frame
    rotated by `rotation` and moved to `center`."""

    joint: np.ndarray  # Pinocchio joint id carrying each box
    rotation: np.ndarray  # (K, 3, 3) box axes in that joint's frame
    center: np.ndarray  # (K, 3)
    half: np.ndarray  # (K, 3) half side lengths
    friction: np.ndarray  # (K,)


@dataclass
class PlanningModel:
    """The Pinocchio model of a scene plus what the contact model needs to query it fast."""

    scene: Scene
    model: pin.Model
    data: pin.Data
    n_obj_q: int
    n_obj_v: int
    obj_joint: int  # joint id whose frame is the object frame
    moving_joints: np.ndarray  # joint ids whose placements and Jacobians are queried each step
    spheres: SphereTable
    sphere_slot: np.ndarray  # (S,) index of each sphere's joint in `moving_joints`
    obj_slot: int  # index of the object joint in `moving_joints`
    robot_pairs: np.ndarray  # (P, 2) sphere index pairs that may touch each other
    support_mask: np.ndarray  # (J, nv) 1 where a velocity coordinate moves moving joint J
    boxes: BoxTable | None = None  # robot boxes, met by the object's contact points
    box_slot: np.ndarray | None = None  # (K,) index of each box's joint in `moving_joints`
    obj_points: np.ndarray | None = None  # (N, 3) the object's contact points in its frame
    # Index tables that queries derive from the fields above once (factory/planning/collision.py).
    cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def nq(self) -> int:
        """Configuration size."""
        return self.model.nq

    @property
    def nv(self) -> int:
        """Velocity (tangent) size."""
        return self.model.nv

    @property
    def n_robot(self) -> int:
        """Number of actuated robot joints."""
        return self.model.nv - self.n_obj_v

    def integrate(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """q (+) dq on the configuration manifold."""
        if self.scene.obj.motion == "planar":
            return q + dq  # every joint is a vector-space joint
        return pin.integrate(self.model, q, dq)

    def difference(self, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
        """The tangent vector dq with q0 (+) dq = q1."""
        if self.scene.obj.motion == "planar":
            return q1 - q0
        return pin.difference(self.model, q0, q1)

    def object_difference(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """The object's tangent vector d (the coordinates of B's object rows) with a (+) d = b."""
        if self.scene.obj.motion == "planar":
            return b - a
        return _SE3.difference(np.asarray(a, float), np.asarray(b, float))

    def object_position_rows(self, a: np.ndarray) -> np.ndarray:
        """P with (world position of a (+) d) ~ position of a + P d to first order: the object's
        bounded coordinates (x, y of the planar object; x, y, z of a free one)."""
        if self.scene.obj.motion == "planar":
            return np.eye(2, 3)
        x, y, z, w = np.asarray(a, float)[3:7]
        R = pin.Quaternion(w, x, y, z).normalized().toRotationMatrix()
        return np.hstack([R, np.zeros((3, 3))])


_SE3 = pin.liegroups.SE3()  # a free object's configuration space, as Pinocchio's free flyer


def _inertia(inertial: Inertial) -> pin.Inertia:
    """Spatial inertia about the link frame from mass, centre of mass and the inertia tensor."""
    return pin.Inertia(float(inertial.mass), np.asarray(inertial.com, float), inertial.tensor())


def build_planning_model(scene: Scene) -> PlanningModel:
    """Compile `scene` into a Pinocchio model with sphere tables and candidate contact pairs."""
    model = pin.Model()
    obj = scene.obj
    obj_inertia = _inertia(Inertial(obj.mass, (0.0, 0.0, 0.0), obj.inertia_diag))
    if obj.motion == "planar":
        place = pin.SE3(np.eye(3), np.array([0.0, 0.0, obj.plane_height]))
        jx = model.addJoint(0, pin.JointModelPX(), place, f"{obj.name}_x")
        jy = model.addJoint(jx, pin.JointModelPY(), pin.SE3.Identity(), f"{obj.name}_y")
        obj_joint = model.addJoint(jy, pin.JointModelRZ(), pin.SE3.Identity(), f"{obj.name}_yaw")
        n_obj_q = n_obj_v = 3
    elif obj.motion == "free":
        obj_joint = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), f"{obj.name}_free")
        n_obj_q, n_obj_v = 7, 6
    else:
        raise BadConfig(f"object motion must be 'planar' or 'free', got {obj.motion!r}")
    model.appendBodyToJoint(obj_joint, obj_inertia, pin.SE3.Identity())

    sph_joint, sph_local, sph_r, sph_mu, sph_robot, sph_names = [], [], [], [], [], []
    box_joint, box_rot, box_center, box_half, box_mu = [], [], [], [], []
    for ri, robot in enumerate(scene.robots):
        T_model = link_frames(robot)
        root = robot.links[0].name
        # Each link is carried by a joint id with a fixed offset from that joint's frame.
        carrier = {root: (0, robot.base.matrix() @ T_model[root])}
        for joint in robot.ordered_joints():
            jid_p, T_jp_parent = carrier[joint.parent]
            T_jp_child = T_jp_parent @ relative(T_model[joint.parent], T_model[joint.child])
            if joint.kind == "fixed":
                carrier[joint.child] = (jid_p, T_jp_child)
                continue
            axis = T_model[joint.child][:3, :3].T @ np.asarray(joint.axis, float)
            axis /= np.linalg.norm(axis)
            jid = model.addJoint(
                jid_p,
                pin.JointModelRevoluteUnaligned(axis),
                pin.SE3(T_jp_child[:3, :3], T_jp_child[:3, 3]),
                f"{robot.name}/{joint.name}",
                np.array([joint.effort]),
                np.array([10.0]),
                np.array([joint.lower]),
                np.array([joint.upper]),
            )
            carrier[joint.child] = (jid, np.eye(4))
        for link in robot.links:
            jid, T_j_link = carrier[link.name]
            X = pin.SE3(T_j_link[:3, :3], T_j_link[:3, 3])
            model.appendBodyToJoint(jid, X.act(_inertia(link.inertial)), pin.SE3.Identity())
            for k, sph in enumerate(link.spheres):
                sph_joint.append(jid)
                sph_local.append(T_j_link[:3, :3] @ np.asarray(sph.center, float) + T_j_link[:3, 3])
                sph_r.append(sph.radius)
                sph_mu.append(sph.friction)
                sph_robot.append(ri)
                sph_names.append(sphere_name(robot, link, k))
            for box in link.boxes:
                box_joint.append(jid)
                box_rot.append(T_j_link[:3, :3])
                box_center.append(T_j_link[:3, :3] @ np.asarray(box.center, float) + T_j_link[:3, 3])
                box_half.append(0.5 * np.asarray(box.size, float))
                box_mu.append(box.friction)

    spheres = SphereTable(
        joint=np.array(sph_joint, dtype=int),
        local=np.array(sph_local, dtype=float).reshape(-1, 3),
        radius=np.array(sph_r, dtype=float),
        friction=np.array(sph_mu, dtype=float),
        robot=np.array(sph_robot, dtype=int),
        names=tuple(sph_names),
    )
    boxes = None
    if box_joint:
        if not obj.contact_points:
            raise BadConfig(f"scene {scene.name}: robot boxes need the object's contact_points")
        boxes = BoxTable(
            np.array(box_joint, dtype=int),
            np.array(box_rot),
            np.array(box_center),
            np.array(box_half),
            np.array(box_mu),
        )
    moving = sorted(set(spheres.joint.tolist()) | set(box_joint) | {obj_joint})
    slot_of = {j: i for i, j in enumerate(moving)}
    # World-fixed spheres (joint 0) get a slot too; its Jacobian is zero.
    pairs = []
    parents = list(model.parents)
    for a in range(len(sph_r)):
        for b in range(a + 1, len(sph_r)):
            ja, jb = spheres.joint[a], spheres.joint[b]
            if spheres.robot[a] != spheres.robot[b]:
                pairs.append((a, b))
            elif scene.self_collision and ja != jb and parents[ja] != jb and parents[jb] != ja:
                pairs.append((a, b))
    mask = np.zeros((len(moving), model.nv))
    for k, j in enumerate(moving):
        for a in model.supports[j]:
            if a > 0:
                iv, nv_a = model.joints[a].idx_v, model.joints[a].nv
                mask[k, iv : iv + nv_a] = 1.0
    return PlanningModel(
        scene=scene,
        model=model,
        data=model.createData(),
        n_obj_q=n_obj_q,
        n_obj_v=n_obj_v,
        obj_joint=obj_joint,
        moving_joints=np.array(moving, dtype=int),
        spheres=spheres,
        sphere_slot=np.array([slot_of[j] for j in spheres.joint], dtype=int),
        obj_slot=slot_of[obj_joint],
        robot_pairs=np.array(pairs, dtype=int).reshape(-1, 2),
        support_mask=mask,
        boxes=boxes,
        box_slot=None if boxes is None else np.array([slot_of[j] for j in boxes.joint], dtype=int),
        obj_points=None if boxes is None else np.array(obj.contact_points, dtype=float).reshape(-1, 3),
    )


def sphere_positions(pm: PlanningModel, q: np.ndarray) -> np.ndarray:
    """World positions (S, 3) of all robot collision spheres at configuration q."""
    pin.forwardKinematics(pm.model, pm.data, q)
    T = _placements(pm)
    s = pm.sphere_slot
    return np.einsum("sij,sj->si", T[s, :3, :3], pm.spheres.local) + T[s, :3, 3]


def sphere_positions_many(pm: PlanningModel, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sphere positions (n, S, 3) and the object's rotation (n, 3, 3) and position (n, 3) at each
    configuration of qs (n, nq), from one batched kinematics pass (factory.contact.batch_kinematics:
    `sphere_positions` of each to rounding)."""
    kin = pm.cache.get("batch_kinematics")
    if kin is None:
        kin = pm.cache["batch_kinematics"] = compile_kinematics(
            pm.model, pm.spheres.joint, pm.spheres.local, pm.obj_joint
        )
    return positions_many(kin, np.asarray(qs, float))


def _placements(pm: PlanningModel) -> np.ndarray:
    """Homogeneous placements (J, 4, 4) of the moving joints after forward kinematics."""
    oMi = pm.data.oMi
    return np.array([oMi[j].homogeneous for j in pm.moving_joints.tolist()])


def kinematics(pm: PlanningModel, q: np.ndarray):
    """Placements (J, 4, 4) of the moving joints and their spatial Jacobians (J, 6, nv).

    The Jacobians are in the WORLD frame (linear part = velocity of the point at the world origin),
    so the velocity of any point p on body j is J_lin + omega x p with p in world coordinates.
    """
    pin.computeJointJacobians(pm.model, pm.data, q)  # also runs forward kinematics
    return _placements(pm), pm.data.J[None, :, :] * pm.support_mask[:, None, :]
