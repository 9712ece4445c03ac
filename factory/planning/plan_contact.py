"""PlanContact (the paper's Problem 1): one command that moves the object toward a desired pose.

The nominal command u_bar is the command in force (the previous one; q_a right after a grasp), so
the linearisation is taken while the arms squeeze: at u_bar = q_a there is no normal force and
the smoothed B cannot see that friction would turn the object (measured: segments stalled after
a few steps). The smoothed model gives the sensitivity B at u_bar; the prediction is
q_obj+(u_bar + du) ~ f(q, u_bar)_obj + B_obj du with f the forward step. The QP
    min |W (q_obj+(u_bar) + B_obj du - q_des)|^2 + rho |du|^2
    s.t. |du|_inf <= s,  padded joint limits on u_bar + du,  predicted object xy inside the bounds
is solved by ProxSuite for each trust region s of a halving schedule; a command counts only if the
forward step from it really brings the object closer to q_des, and the best of them is kept
(`selection="best"`; `"first"` keeps the largest s that improves, one QP when it does).

Why the forward step is not the kappa = 100 barrier step by default: the barrier acts at a distance.
With the arms a few centimetres from the cylinder and u = q_a it moves the object ~4 cm per step
(measured), a force MuJoCo does not have, so plans made with it cannot be executed. The barrier
gives the gradient B (its purpose); the states are propagated by the exact step (kappa -> inf), or
by a barrier step with a large `forward_kappa` if one is configured.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factory.contact import ContactModel
from factory.contact.solvers import SolverError, solve_dense_qp
from factory.errors import BadConfig
from factory.planning.collision import min_clearance, object_clearance
from factory.planning.grasp import robot_slices
from factory.tasks import Task

ROUND_DECIMALS = 11


@dataclass(frozen=True)
class PlanContactConfig:
    """Trust region, regularisation and limits of PlanContact."""

    trust_region: float = 0.08  # rad, |du|_inf at the first try
    min_trust_region: float = 0.01  # give up below this
    regularization: float = 1e-2  # rho
    # W on the object's tangent coordinates; None: the task's `contact_weights`; one number: the
    # same weight on every coordinate.
    weights: tuple[float, ...] | None = None
    limit_padding: float = 0.05  # fraction of each joint range kept free at both ends
    bounds_margin: float = 0.03  # m kept between predicted object positions and the pose bounds
    keep_margin: bool = False  # the forward step's positions too (else: inside the bounds themselves)
    min_improvement: float = 1e-4  # required decrease of the weighted error
    forward_kappa: float | None = None  # None: exact step; else a barrier step with this kappa
    kappa: float | None = None  # smoothing of B; None: the scene's contact parameters
    squeeze_weight: float = 3.0  # on |u - q_a|^2, the commanded spring offset
    approach_gap: float = 0.005  # m; an arm further than this from the object may turn back to it
    impulse_rows: bool = True  # keep the linearised barrier impulses non-negative (CTR-like)
    # "best": solve the QP at every trust region of the halving schedule and keep the step whose
    # forward step lands closest to q_des; "first": the largest trust region that improves at all.
    selection: str = "best"

    def __post_init__(self):
        if self.selection not in ("best", "first"):
            raise BadConfig(f"selection must be 'best' or 'first', got {self.selection!r}")
        if not 0 < self.min_trust_region <= self.trust_region:
            raise BadConfig("need 0 < min_trust_region <= trust_region")


@dataclass(frozen=True)
class ContactStep:
    """An accepted PlanContact step."""

    u: np.ndarray  # the command
    q_next: np.ndarray  # smoothed next configuration
    error: float  # weighted object error to q_des after the step
    trust_region: float
    approach: bool = False  # the step only closes the gap between the arms and the object


def padded_limits(cm: ContactModel, padding: float) -> tuple[np.ndarray, np.ndarray]:
    """Joint limits shrunk by `padding` of each range at both ends."""
    span = cm.upper - cm.lower
    return cm.lower + padding * span, cm.upper - padding * span


def contact_weights(task: Task, cfg: PlanContactConfig) -> np.ndarray:
    """W of PlanContact's loss on the object's tangent coordinates."""
    return np.asarray(task.contact_weights if cfg.weights is None else cfg.weights, dtype=float)


def object_error(cm: ContactModel, task: Task, cfg: PlanContactConfig, q_obj: np.ndarray, q_des: np.ndarray) -> float:
    """Weighted tangent distance between object poses (a planar yaw is compared unwrapped, as planned)."""
    return float(np.linalg.norm(contact_weights(task, cfg) * cm.pm.object_difference(q_des, q_obj)))


@dataclass(frozen=True)
class Linearization:
    """The one-step model at q around the nominal command u_bar."""

    B: np.ndarray  # (nv, n_robot) from the smoothed step
    base: np.ndarray  # forward step's object pose at u_bar
    z: np.ndarray  # barrier impulses at u_bar
    dz_du: np.ndarray  # their sensitivity to the command


def forward(cm: ContactModel, q: np.ndarray, u: np.ndarray, cfg: PlanContactConfig) -> np.ndarray:
    """The planner's forward step (see the module docstring)."""
    if cfg.forward_kappa is None:
        return cm.exact_step(q, u).q_next
    return cm.smoothed_step(q, u, kappa=cfg.forward_kappa).q_next


def linearize(
    cm: ContactModel, q: np.ndarray, u_bar: np.ndarray, cfg: PlanContactConfig = PlanContactConfig()
) -> Linearization:
    """B of the smoothed model and the forward step's object pose, both at u_bar."""
    sm = cm.smoothed_step(q, u_bar, kappa=cfg.kappa)
    return Linearization(sm.B, forward(cm, q, u_bar, cfg)[: cm.pm.n_obj_q], sm.z, sm.dz_du)


def plan_contact(
    cm: ContactModel,
    task: Task,
    q: np.ndarray,
    q_des: np.ndarray,
    u_bar: np.ndarray,
    cfg: PlanContactConfig = PlanContactConfig(),
    lin: Linearization | None = None,
) -> ContactStep | None:
    """The best accepted command toward q_des from q, or None if no trust region improves."""
    n_o = cm.pm.n_obj_q
    if lin is None:
        try:
            lin = linearize(cm, q, u_bar, cfg)
        except SolverError:  # a state the contact QP cannot resolve: no step from here
            return None
    n_v = cm.pm.n_obj_v
    Bo = lin.B[:n_v]
    base = lin.base
    W = contact_weights(task, cfg)
    WB = W[:, None] * Bo
    P = cm.pm.object_position_rows(base)  # bounded position coordinates of the prediction
    n_p = len(P)
    # The squeeze term: u - q_a is the spring offset that makes the contact force; penalising it
    # keeps forces small, and a quasi-static plan held by large balanced forces squirts the
    # cylinder out in MuJoCo when the balance shifts (measured: most rejected demos).
    q_a = q[n_o:]
    H = 2.0 * (WB.T @ WB + (cfg.regularization + cfg.squeeze_weight) * np.eye(cm.n_robot))
    g = 2.0 * (WB.T @ (W * -cm.pm.object_difference(base, q_des)) + cfg.squeeze_weight * (u_bar - q_a))
    lo, hi = padded_limits(cm, cfg.limit_padding)
    # Predicted object xy stays inside the bounds less a margin (or at least no further out).
    lb_xy = np.minimum(task.pose_lb[:n_p] + cfg.bounds_margin, base[:n_p])
    ub_xy = np.maximum(task.pose_ub[:n_p] - cfg.bounds_margin, base[:n_p])
    C = np.vstack([np.eye(cm.n_robot), P @ Bo])
    if cfg.impulse_rows and len(lin.z):
        # CTR-like rows: the linearised barrier impulses stay >= 0, so the linear model cannot
        # "pull" the object by retreating from a far contact (a barrier artefact).
        C = np.vstack([C, lin.dz_du])
    err0 = object_error(cm, task, cfg, q[:n_o], q_des)

    def evaluate(u):
        """The candidate step from command u, or None if it is not admissible."""
        u = np.round(np.clip(u, lo, hi), ROUND_DECIMALS)
        try:
            q_next = np.round(forward(cm, q, u, cfg), ROUND_DECIMALS)
        except SolverError:  # a jammed, deeply overlapping step: not a candidate
            return None
        robot_ok = bool(np.all((q_next[n_o:] >= cm.lower) & (q_next[n_o:] <= cm.upper)))
        margin = cfg.bounds_margin if cfg.keep_margin else 0.0
        if not (robot_ok and _inside_or_not_further(task, q[:n_p], q_next[:n_p], margin)):
            return None
        if task.support_points and supports(cm, q_next, task.support_gap) < task.support_points:
            return None
        return u, q_next, object_error(cm, task, cfg, q_next[:n_o], q_des)

    best, best_s = None, cfg.trust_region
    s = cfg.trust_region
    while s >= cfg.min_trust_region - 1e-12:
        lower = np.concatenate([np.maximum(-s, lo - u_bar), lb_xy - base[:n_p]])
        upper = np.concatenate([np.minimum(s, hi - u_bar), ub_xy - base[:n_p]])
        lower[: cm.n_robot] = np.minimum(lower[: cm.n_robot], upper[: cm.n_robot])  # u_bar beyond padding
        if len(C) > len(lower):
            lower = np.concatenate([lower, -lin.z])
            upper = np.concatenate([upper, np.full(len(lin.z), 1e20)])
        try:
            du = solve_dense_qp(H, g, C, lower, upper)
        except SolverError:
            return None  # du = 0 is feasible by construction, so this is numerical trouble
        # Rounded far below any physical scale (in `evaluate`): Eigen and numpy reductions sum in
        # an order that depends on memory alignment, so raw results differ by ~1e-18 from run to
        # run (measured) and a long plan amplifies that; rounding keeps a seed bit-for-bit identical.
        cand = evaluate(u_bar + du)
        if cand is not None and cand[2] < err0 - cfg.min_improvement:
            if best is None or cand[2] < best[2] - 1e-12:
                best, best_s = cand, s
            if cfg.selection == "first":
                break
        s *= 0.5
    if best is not None:
        u, q_next, err = best
        return ContactStep(u, q_next, err, best_s)
    return _approach_step(cm, task, q, u_bar, err0, cfg, lo, hi)


def _approach_step(
    cm: ContactModel, task: Task, q, u_bar, err0: float, cfg: PlanContactConfig, lo, hi
) -> ContactStep | None:
    """Turn the first joint of every arm that has lost the object back toward it (as the grasp
    sampler's sweep does), stopping just short of contact; the object is not touched.

    Needed because a pushed object slides off the arms: the smoothed B still sees it (the barrier
    reaches 0.2 m) and predicts progress, but the exact step has no contact and nothing moves
    (measured: the most common way a segment stalled).
    """
    n_o = cm.pm.n_obj_q
    if task.grasp_sweeps is None:
        return None  # a task without sweep directions (a hand) has no approach move
    u = u_bar.copy()
    moved = False
    for robot, sl in enumerate(robot_slices(cm)):
        q_try = np.concatenate([q[:n_o], u])
        if object_clearance(cm, q_try, robot) <= cfg.approach_gap:
            continue
        j = sl.start
        direction = np.sign(task.grasp_sweeps[j, 1] - task.grasp_sweeps[j, 0])

        def clear(d, j=j, direction=direction, robot=robot):  # called only in this iteration
            x = u.copy()
            x[j] = np.clip(u_bar[j] + direction * d, lo[j], hi[j])
            return min_clearance(cm, np.concatenate([q[:n_o], x]), robot) > 0.5 * cfg.approach_gap

        a, b = 0.0, cfg.trust_region
        if clear(b):
            a = b
        else:
            while b - a > 1e-3:
                m = 0.5 * (a + b)
                a, b = (m, b) if clear(m) else (a, m)
        if a > 1e-3:
            u[j] = np.clip(u_bar[j] + direction * a, lo[j], hi[j])
            moved = True
    if not moved:
        return None
    u = np.round(u, ROUND_DECIMALS)
    try:
        q_next = np.round(forward(cm, q, u, cfg), ROUND_DECIMALS)
    except SolverError:
        return None
    if np.max(np.abs(q_next[:n_o] - q[:n_o])) > 1e-6:
        return None  # it touched the object after all; let the caller stop here
    return ContactStep(u, q_next, err0, cfg.trust_region, approach=True)


def supports(cm: ContactModel, q: np.ndarray, gap: float) -> int:
    """How many of the object's contact points lie within `gap` of a robot box beneath them."""
    if cm.pm.boxes is None:
        return 0
    c = cm.detect(q)
    return int(np.sum((c.phi < gap) & (c.normal[:, 2] < -0.7) & (c.b == -1) & (c.a >= len(cm.pm.spheres.radius))))


def _inside_or_not_further(task: Task, xy: np.ndarray, xy_next: np.ndarray, margin: float = 0.0) -> bool:
    """The next object position is inside the pose bounds (shrunk by `margin`), or no further
    outside than now."""
    n = len(xy)

    def excess(p):
        return np.maximum(task.pose_lb[:n] + margin - p, 0.0) + np.maximum(p - task.pose_ub[:n] + margin, 0.0)

    return bool(np.all(excess(xy_next) <= excess(xy) + 1e-9))
