"""Sphere centres of many configurations at once, for the planner's collision checks.

The planning model's joint tree (Pinocchio's joint placements, axes and parents, nothing of the
simulator's scene) is compiled into a kinematics-only MuJoCo model: one body per joint, a site
per collision sphere. `mj_kinematics` then writes every sphere centre and the object's placement
into contiguous arrays, where Pinocchio's Python binding hands back one joint placement at a time
(an `oMi[j]` and its `.homogeneous` per joint per configuration: 6 of the 9 µs a configuration's
check cost on IiwaBimanual, measured with bench/generation_profile.py). The values agree with Pinocchio's to
rounding (about 1e-16 m, tests/test_collision.py); contact detection, which needs Jacobians,
stays on Pinocchio.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import pinocchio as pin

from factory.errors import BadConfig


@dataclass(frozen=True)
class BatchKinematics:
    model: mujoco.MjModel
    data: mujoco.MjData  # scratch state: one query at a time, like the planning model's pin.Data
    qpos_of_q: np.ndarray  # (nq,) where each Pinocchio coordinate goes in MuJoCo's qpos
    obj_body: int  # the body of the object's joint
    site_of_sphere: np.ndarray | None  # (S,) MuJoCo's site of each sphere; None: the same order


def _hinge_or_slide(joint) -> tuple[mujoco.mjtJoint, np.ndarray]:
    name = joint.shortname()
    if name == "JointModelRevoluteUnaligned":
        return mujoco.mjtJoint.mjJNT_HINGE, np.asarray(joint.extract().axis, float)
    for prefix, kind in (("JointModelR", mujoco.mjtJoint.mjJNT_HINGE), ("JointModelP", mujoco.mjtJoint.mjJNT_SLIDE)):
        if name in (prefix + "X", prefix + "Y", prefix + "Z"):
            return kind, np.eye(3)["XYZ".index(name[-1])]
    raise BadConfig(f"batched kinematics: joint type {name} is not supported")


def compile_kinematics(model: pin.Model, sphere_joint: np.ndarray, sphere_local: np.ndarray, obj_joint: int):
    """The kinematics-only MuJoCo model of a Pinocchio tree with a site per sphere."""
    spec = mujoco.MjSpec()
    bodies = {0: spec.worldbody}
    free_q: list[tuple[int, str]] = []
    for j in range(1, model.njoints):
        M = model.jointPlacements[j]
        body = bodies[model.parents[j]].add_body()
        body.name = f"joint{j}"
        body.pos = M.translation
        body.quat = pin.Quaternion(M.rotation).coeffs()[[3, 0, 1, 2]]  # MuJoCo: w first
        # Never simulated; MuJoCo only refuses a moving body without mass.
        body.mass, body.inertia, body.explicitinertial = 1.0, [1e-3, 1e-3, 1e-3], True
        joint = body.add_joint()
        joint.name = f"joint{j}"
        if model.joints[j].shortname() == "JointModelFreeFlyer":
            if model.parents[j] != 0 or not np.allclose(M.homogeneous, np.eye(4)):
                raise BadConfig("batched kinematics: a free joint must sit at the world origin")
            joint.type = mujoco.mjtJoint.mjJNT_FREE
            free_q.append((j, joint.name))
        else:
            joint.type, joint.axis = _hinge_or_slide(model.joints[j])
        bodies[j] = body
    for s in range(len(sphere_joint)):
        site = bodies[int(sphere_joint[s])].add_site()
        site.name, site.pos = f"sphere{s}", sphere_local[s]
    mj = spec.compile()
    # MuJoCo numbers sites body by body, so spheres of interleaved joints change order.
    sites = np.array([mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, f"sphere{s}") for s in range(len(sphere_joint))])
    qpos_of_q = np.empty(model.nq, int)
    for j in range(1, model.njoints):
        i, nq = model.joints[j].idx_q, model.joints[j].nq
        adr = mj.jnt_qposadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, f"joint{j}")]
        # A free flyer is [xyz, quaternion xyzw] in Pinocchio, [xyz, quaternion wxyz] in MuJoCo.
        qpos_of_q[i : i + nq] = adr + (np.array([0, 1, 2, 4, 5, 6, 3]) if nq == 7 else np.arange(nq))
    obj_body = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, f"joint{obj_joint}")
    same = bool(np.array_equal(sites, np.arange(len(sites))))
    return BatchKinematics(mj, mujoco.MjData(mj), qpos_of_q, obj_body, None if same else sites)


def positions_many(kin: BatchKinematics, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sphere centres (n, S, 3) and the object's rotation (n, 3, 3) and position (n, 3) at each
    configuration of qs (n, nq)."""
    n = len(qs)
    qpos = np.empty((n, kin.model.nq))
    qpos[:, kin.qpos_of_q] = qs
    centers = np.empty((n, kin.model.nsite, 3))
    R = np.empty((n, 9))
    t = np.empty((n, 3))
    d, m, b = kin.data, kin.model, kin.obj_body
    for k in range(n):
        d.qpos[:] = qpos[k]
        mujoco.mj_kinematics(m, d)
        centers[k] = d.site_xpos
        R[k] = d.xmat[b]
        t[k] = d.xpos[b]
    if kin.site_of_sphere is not None:
        centers = centers[:, kin.site_of_sphere]
    return centers, R.reshape(n, 3, 3), t
