"""Contact detection: every candidate pair within the detection tolerance, with its Jacobian."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factory.contact.geometry import cross, point_box_local, sphere_shape, sphere_shape_distance, sphere_sphere
from factory.contact.planning_model import PlanningModel, kinematics, sphere_positions


@dataclass(frozen=True)
class Contacts:
    """The m pairs closer than the detection tolerance at one configuration."""

    phi: np.ndarray  # (m,) signed distance
    normal: np.ndarray  # (m, 3) unit normal from B to A
    p_a: np.ndarray  # (m, 3) witness point on A
    p_b: np.ndarray  # (m, 3) witness point on B
    mu: np.ndarray  # (m,) friction coefficient
    a: np.ndarray  # (m,) sphere index of A
    b: np.ndarray  # (m,) sphere index of B, or -1 for the object
    J_ab: np.ndarray  # (m, 12, nv) world spatial Jacobians of the bodies of A and of B, stacked

    def __len__(self) -> int:
        return len(self.phi)

    def pair_keys(self) -> tuple[tuple[int, int], ...]:
        """Identity of each pair, used to tell whether two contact sets match (for warm starts)."""
        return tuple(zip(self.a.tolist(), self.b.tolist()))

    def project(self, dirs: np.ndarray) -> np.ndarray:
        """Rows d' J_rel (m, k, nv) for k world directions per contact (m, k, 3).

        J_rel maps v to the velocity of A's witness point relative to B's. With world-frame
        Jacobians the point velocity is v_O + omega x p, and d'(omega x p) = (p x d)' omega.
        """
        D = np.concatenate([dirs, cross(self.p_a[:, None, :], dirs), -dirs, -cross(self.p_b[:, None, :], dirs)], axis=2)
        return np.matmul(D, self.J_ab)

    @property
    def jac(self) -> np.ndarray:
        """Relative point-velocity Jacobians (m, 3, nv)."""
        return self.project(np.broadcast_to(np.eye(3), (len(self), 3, 3)))


def combine_friction(mu_a, mu_b):
    """Friction of a pair from its two surfaces (harmonic-mean rule; equal values stay unchanged)."""
    return 2.0 * mu_a * mu_b / (mu_a + mu_b)


def detect(pm: PlanningModel, q: np.ndarray, tolerance: float) -> Contacts:
    """All robot-object and robot-robot sphere pairs with signed distance below `tolerance`."""
    T, J = kinematics(pm, q)
    sp = pm.spheres
    slot = pm.sphere_slot
    centers = np.einsum("sij,sj->si", T[slot, :3, :3], sp.local) + T[slot, :3, 3]

    o = pm.obj_slot
    phi_o, n_o, pa_o, pb_o = sphere_shape(centers, sp.radius, T[o, :3, :3], T[o, :3, 3], pm.scene.obj.shape)
    keep_o = np.nonzero(phi_o < tolerance)[0]

    # Cheap centre distances first; witness points only for the pairs that are kept.
    ia, ib = pm.robot_pairs[:, 0], pm.robot_pairs[:, 1]
    d = centers[ia] - centers[ib]
    gap = np.sqrt(np.einsum("ij,ij->i", d, d)) - sp.radius[ia] - sp.radius[ib]
    kr = np.nonzero(gap < tolerance)[0]
    ia, ib = ia[kr], ib[kr]
    phi_r, n_r, pa_r, pb_r = sphere_sphere(centers[ia], sp.radius[ia], centers[ib], sp.radius[ib])

    a = np.concatenate([keep_o, ia])
    b = np.concatenate([np.full(len(keep_o), -1), ib])
    slot_b = np.concatenate([np.full(len(keep_o), o), slot[ib]])
    mu_b = np.concatenate([np.full(len(keep_o), pm.scene.obj.friction), sp.friction[ib]])
    c = Contacts(
        phi=np.concatenate([phi_o[keep_o], phi_r]),
        normal=np.concatenate([n_o[keep_o], n_r]),
        p_a=np.concatenate([pa_o[keep_o], pa_r]),
        p_b=np.concatenate([pb_o[keep_o], pb_r]),
        mu=combine_friction(sp.friction[a], mu_b),
        a=a,
        b=b,
        J_ab=np.concatenate([J[slot[a]], J[slot_b]], axis=1),
    )
    return c if pm.boxes is None else _with_box_contacts(pm, c, T, J, tolerance)


def box_points(pm: PlanningModel, T: np.ndarray):
    """Signed distance (K, N), outward box normal (K, N, 3) and closest box point (K, N, 3), world
    frame, of every object contact point to every robot box; also the points (N, 3)."""
    assert pm.boxes is not None and pm.box_slot is not None and pm.obj_points is not None
    bx = pm.boxes
    To = T[pm.obj_slot]
    pts = pm.obj_points @ To[:3, :3].T + To[:3, 3]
    Tj = T[pm.box_slot]
    R = np.einsum("kij,kjl->kil", Tj[:, :3, :3], bx.rotation)  # box axes in the world
    t = np.einsum("kij,kj->ki", Tj[:, :3, :3], bx.center) + Tj[:, :3, 3]
    K, N = len(t), len(pts)
    phi, n, closest = np.empty((K, N)), np.empty((K, N, 3)), np.empty((K, N, 3))
    for k in range(K):
        local = (pts - t[k]) @ R[k]
        phi[k], n_l, c_l = point_box_local(local, bx.half[k])
        n[k], closest[k] = n_l @ R[k].T, c_l @ R[k].T + t[k]
    return phi, n, closest, pts


def _with_box_contacts(pm: PlanningModel, c: Contacts, T: np.ndarray, J: np.ndarray, tolerance: float) -> Contacts:
    """`c` plus a contact for every (robot box, object point) pair within the tolerance; the box
    is body A, the object body B, and pair (k, i) is numbered S + k N + i after the spheres."""
    assert pm.boxes is not None and pm.box_slot is not None and pm.obj_points is not None
    phi, n, closest, pts = box_points(pm, T)
    k, i = np.nonzero(phi < tolerance)
    if not len(k):
        return c
    N = len(pts)
    S = len(pm.spheres.radius)
    return Contacts(
        phi=np.concatenate([c.phi, phi[k, i]]),
        normal=np.concatenate([c.normal, -n[k, i]]),  # from the object's point toward the box
        p_a=np.concatenate([c.p_a, closest[k, i]]),
        p_b=np.concatenate([c.p_b, pts[i]]),
        mu=np.concatenate([c.mu, combine_friction(pm.boxes.friction[k], pm.scene.obj.friction)]),
        a=np.concatenate([c.a, S + k * N + i]),
        b=np.concatenate([c.b, np.full(len(k), -1)]),
        J_ab=np.concatenate([c.J_ab, np.concatenate([J[pm.box_slot[k]], J[np.full(len(k), pm.obj_slot)]], axis=1)]),
    )


def clearance(pm: PlanningModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distances of every robot sphere to the object (S,) and of every robot pair (P,).

    The collision checker of the planners: no Jacobians, no tolerance cut-off.
    """
    centers = sphere_positions(pm, q)  # runs forward kinematics, so oMi below is current
    T_o = pm.data.oMi[pm.obj_joint]
    sp = pm.spheres
    phi_o = sphere_shape_distance(centers, sp.radius, T_o.rotation, T_o.translation, pm.scene.obj.shape)
    ia, ib = pm.robot_pairs[:, 0], pm.robot_pairs[:, 1]
    d = centers[ia] - centers[ib]
    return phi_o, np.sqrt(np.einsum("ij,ij->i", d, d)) - sp.radius[ia] - sp.radius[ib]
