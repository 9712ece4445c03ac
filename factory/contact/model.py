"""The convex quasi-dynamic contact model (CQDC): exact and log-barrier-smoothed steps with B and c.

One step over h seconds chooses the generalized velocity v (q+ = q (+) h v) minimising
    1/2 v'Qv - b'v,   Q = blockdiag(eps M_u, h^2 K_a),   b = [h tau_u ; h K_a (u - q_a)]
subject to a friction pyramid per contact (Anitescu's relaxation), one row per ray d_j:
    (n + mu d_j)' J v + phi / h >= 0.
K_a acts as a joint spring pulling the robot toward the command u; the object "mass" eps M_u only
regularises (it keeps a free object still). The smoothed step replaces the constraints by a log
barrier weighted against kappa times the cost; its solution is smooth in u, and the implicit
function theorem gives B = dq+/du = kappa h^2 H^-1 E_a K_a from the final Newton Hessian H.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dpotrs

from factory.contact.detection import Contacts, detect
from factory.contact.geometry import cross
from factory.contact.planning_model import PlanningModel, build_planning_model
from factory.contact.scene import ContactParams, Scene
from factory.contact.solvers import barrier_newton, solve_qp, strictly_feasible_point
from factory.errors import BadConfig, FactoryError


def object_mass_diag(scene: Scene, params: ContactParams) -> np.ndarray:
    """Diagonal of eps M_u, scaled so that max(eps M_u) * mass_scale = min(K_a) h^2."""
    obj = scene.obj
    if obj.motion == "planar":
        M = np.array([obj.mass, obj.mass, obj.inertia_diag[2]])
    else:
        M = np.array([obj.mass] * 3 + list(obj.inertia_diag))
    if params.mass_scale <= 0:
        raise BadConfig("mass_scale must be positive (hold the object with object_fixed=True instead)")
    eps = float(np.min(scene.kp())) * params.h**2 / (params.mass_scale * float(np.max(M)))
    return eps * M


def tangent_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents per normal; for a horizontal normal the first one is horizontal too."""
    nx, ny, nz = normal[:, 0], normal[:, 1], normal[:, 2]
    steep = np.abs(nz) >= 0.9
    # t1 = ref x n with ref = z (or x for near-vertical normals), normalised.
    t1 = np.column_stack([np.where(steep, 0.0, -ny), np.where(steep, -nz, nx), np.where(steep, ny, 0.0)])
    t1 /= np.sqrt(np.einsum("ij,ij->i", t1, t1))[:, None]
    return t1, cross(normal, t1)


def pyramid_rays(contacts: Contacts, n_d: int) -> np.ndarray:
    """Generators n + mu d_j of each contact's friction pyramid, shape (m, n_d, 3)."""
    t1, t2 = tangent_basis(contacts.normal)
    ang = 2.0 * np.pi * np.arange(n_d) / n_d
    ca, sa = np.round(np.cos(ang), 15), np.round(np.sin(ang), 15)
    d = ca[None, :, None] * t1[:, None, :] + sa[None, :, None] * t2[:, None, :]
    return contacts.normal[:, None, :] + contacts.mu[:, None, None] * d


@dataclass(frozen=True)
class StepProblem:
    """The data of one step's convex program (over the free velocity coordinates)."""

    qd: np.ndarray  # diagonal of Q
    b: np.ndarray
    C: np.ndarray  # (m * n_d, n_free) constraint rows
    e: np.ndarray  # phi / h per row
    rays: np.ndarray  # (m, n_d, 3)
    free: np.ndarray  # indices of v that are decision variables (all, or the robot block)


@dataclass(frozen=True)
class StepResult:
    """Outcome of one step: next configuration, velocity, contacts and impulses."""

    q_next: np.ndarray
    v: np.ndarray
    contacts: Contacts
    impulses: np.ndarray  # (m, n_d) impulse along each pyramid ray
    forces: np.ndarray  # (m, 3) contact force on body A (impulse / h)
    iterations: int
    z: np.ndarray  # per-row impulses, kept for warm starts


@dataclass(frozen=True)
class SmoothedStepResult(StepResult):
    """A smoothed step plus its linearisation q+ ~ c (+) B (u' - q_a) around the command used."""

    B: np.ndarray = None  # type: ignore[assignment]  # set by every smoothed step; (nv, n_robot): d/du of q+'s tangent displacement from q, i.e. h dv/du
    c: np.ndarray = None  # type: ignore[assignment]  # (nq,) drift: the linear model's prediction at u' = q_a
    dz_du: np.ndarray = None  # type: ignore[assignment]  # (rows, n_robot): sensitivity of the barrier impulses z to u


class InvalidInput(FactoryError, ValueError):
    """A configuration or command that the model refuses, with the reason in the message."""


class ContactModel:
    """Quasi-dynamic contact model of a scene on its Pinocchio planning model."""

    def __init__(self, scene: Scene, params: ContactParams | None = None):
        self.scene = scene
        self.params = params or scene.contact
        self.pm: PlanningModel = build_planning_model(scene)
        self.lower, self.upper = scene.joint_limits()
        self.kp = scene.kp()
        self.n_robot = self.pm.n_robot
        self.nq, self.nv = self.pm.nq, self.pm.nv
        self._mass_diag = object_mass_diag(scene, self.params)
        self._names = scene.joint_names()

    def with_params(self, **changes) -> ContactModel:
        """A model of the same scene with some contact parameters changed (shares nothing mutable)."""
        return ContactModel(self.scene, replace(self.params, **changes))

    # ----------------------------------------------------------------- validation
    def check_q(self, q) -> np.ndarray:
        """q as a float array, or InvalidInput naming what is wrong."""
        q = self._checked(q, self.nq, "configuration q")
        self._check_limits(q[self.pm.n_obj_q :], "configuration q")
        if self.scene.obj.motion == "free":
            nrm = np.linalg.norm(q[3:7])
            if abs(nrm - 1.0) > 1e-6:
                raise InvalidInput(f"object quaternion q[3:7] must be unit length, has norm {nrm:.6g}")
        return q

    def check_u(self, u) -> np.ndarray:
        """The command as a float array, or InvalidInput naming what is wrong."""
        u = self._checked(u, self.n_robot, "command u")
        self._check_limits(u, "command u")
        return u

    @staticmethod
    def _checked(x, n: int, what: str) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.shape != (n,):
            raise InvalidInput(f"{what} must have shape ({n},), got {x.shape}")
        bad = np.nonzero(~np.isfinite(x))[0]
        if len(bad):
            raise InvalidInput(f"{what} has non-finite entries at indices {bad.tolist()}")
        return x

    def _check_limits(self, x, what: str) -> None:
        out = np.nonzero((x < self.lower - 1e-9) | (x > self.upper + 1e-9))[0]
        if len(out):
            k = int(out[0])
            raise InvalidInput(
                f"{what}: joint {self._names[k]} = {x[k]:.4f} rad is outside its limits "
                f"[{self.lower[k]:.4f}, {self.upper[k]:.4f}]"
                + (f" (and {len(out) - 1} more joints)" if len(out) > 1 else "")
            )

    # ----------------------------------------------------------------- assembly
    def detect(self, q) -> Contacts:
        """Contacts within the detection tolerance at q."""
        return detect(self.pm, self.check_q(q), self.params.detection_tolerance)

    def problem(self, q, u, contacts: Contacts, object_fixed: bool = False) -> StepProblem:
        """Assemble Q, b and the pyramid rows for command u at q."""
        h, n_o = self.params.h, self.pm.n_obj_v
        qd = np.concatenate([self._mass_diag, h * h * self.kp])
        b = np.zeros(self.nv)
        b[:n_o] = h * self._object_gravity(q)
        b[n_o:] = h * self.kp * (u - q[self.pm.n_obj_q :])
        rays = pyramid_rays(contacts, self.params.n_d)
        C = contacts.project(rays).reshape(-1, self.nv)
        e = np.repeat(contacts.phi / h, self.params.n_d)
        free = np.arange(n_o if object_fixed else 0, self.nv)
        return StepProblem(qd[free], b[free], C[:, free], e, rays, free)

    def _object_gravity(self, q) -> np.ndarray:
        """Generalized gravity force on the object's velocity coordinates."""
        obj = self.scene.obj
        if obj.motion == "planar":
            return np.zeros(3)  # gravity is normal to the plane of motion
        x, y, z, w = q[3:7]  # Pinocchio's free flyer stores the quaternion as xyzw
        R = pin.Quaternion(w, x, y, z).normalized().toRotationMatrix()
        return np.concatenate([obj.mass * R.T @ np.asarray(self.params.gravity), np.zeros(3)])

    def _finish(self, q, prob: StepProblem, v_free, z, contacts, iterations):
        v = np.zeros(self.nv)
        v[prob.free] = v_free
        q_next = self.pm.integrate(q, self.params.h * v)
        imp = z.reshape(len(contacts), self.params.n_d) if len(contacts) else np.zeros((0, self.params.n_d))
        forces = np.einsum("md,mdk->mk", imp, prob.rays) / self.params.h
        return q_next, v, imp, forces

    # ----------------------------------------------------------------- steps
    def exact_step(self, q, u, warm_start: StepResult | None = None, object_fixed: bool = False) -> StepResult:
        """The unsmoothed quasi-dynamic step (pyramid QP solved by ProxSuite)."""
        q, u = self.check_q(q), self.check_u(u)
        contacts = detect(self.pm, q, self.params.detection_tolerance)
        prob = self.problem(q, u, contacts, object_fixed)
        x0 = z0 = None
        if warm_start is not None and warm_start.contacts.pair_keys() == contacts.pair_keys():
            x0, z0 = warm_start.v[prob.free], warm_start.z
        sol = solve_qp(prob.qd, prob.b, prob.C, prob.e, x0, z0)
        q_next, v, imp, forces = self._finish(q, prob, sol.v, sol.impulse, contacts, sol.iterations)
        return StepResult(q_next, v, contacts, imp, forces, sol.iterations, sol.impulse)

    def smoothed_step(self, q, u, kappa: float | None = None, object_fixed: bool = False) -> SmoothedStepResult:
        """The log-barrier step with its sensitivity B = dq+/du and drift c."""
        q, u = self.check_q(q), self.check_u(u)
        kappa = float(self.params.kappa if kappa is None else kappa)
        if not kappa > 0:
            raise InvalidInput(f"kappa must be positive, got {kappa}")
        h = self.params.h
        contacts = detect(self.pm, q, self.params.detection_tolerance)
        prob = self.problem(q, u, contacts, object_fixed)
        v0 = None
        if len(prob.e) and np.any(prob.e <= 0.0):  # penetrating: v = 0 is not strictly feasible
            v0 = strictly_feasible_point(prob.qd, prob.C, prob.e, margin=1e-3 / h)
        sol = barrier_newton(prob.qd, prob.b, prob.C, prob.e, kappa, v0)
        z = 1.0 / (kappa * sol.slack)  # barrier impulses: the implied duals
        q_next, v, imp, forces = self._finish(q, prob, sol.v, z, contacts, sol.iterations)
        # dv/du = kappa H^-1 db/du with db/du = h K_a on the robot rows.
        n_f = len(prob.free)
        rhs = np.zeros((n_f, self.n_robot))
        rows = np.arange(n_f - self.n_robot, n_f)
        rhs[rows, np.arange(self.n_robot)] = kappa * h * h * self.kp
        B = np.zeros((self.nv, self.n_robot))
        B[prob.free] = dpotrs(sol.chol, rhs, lower=1)[0]
        dq_c = h * v - B @ (u - q[self.pm.n_obj_q :])
        c = self.pm.integrate(q, dq_c)
        # z = 1 / (kappa slack), slack = C v + e: dz/du = -kappa z^2 C dv/du, with dv/du = B / h.
        dz_du = -(kappa * z * z)[:, None] * (prob.C @ (B[prob.free] / h))
        return SmoothedStepResult(q_next, v, contacts, imp, forces, sol.iterations, z, B=B, c=c, dz_du=dz_du)
