"""The two solvers of one quasi-dynamic step: an exact QP (ProxSuite) and a log-barrier Newton method.

Both solve over v with a diagonal cost matrix Q = diag(qd):
    exact:     min 1/2 v'Qv - b'v                      s.t.  C v + e >= 0
    smoothed:  min kappa (1/2 v'Qv - b'v) - sum log(C v + e)
"""

from __future__ import annotations

import sys
import types
import warnings
from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dpotrf, dpotrs

from factory.errors import FactoryError

PORTABLE_PROXSUITE = "proxsuite.proxsuite_pywrap"  # the build without AVX2 / AVX-512 kernels


def _import_proxsuite() -> types.ModuleType:
    """ProxSuite with its portable build loaded, not the AVX2 or AVX-512 one it picks by default.

    The vectorised builds' results depend on the thread that calls them: the same contact QP
    solved on the main thread, whose stack the kernel places at a random address, comes out in
    different last bits from one process to the next, while on a fresh thread, or with the
    portable build anywhere, the bits are always the same. Through PlanContact's rounding and
    MuJoCo those bits grew into visible differences in the plans and executions, so a job's
    published bytes changed from run to run, whatever its worker count
    (tests/test_determinism.py). On these small problems the portable build is no slower
    (measured: 400 contact QPs of one demo in 110 ms, 130 to 150 ms with the AVX2 build).

    ProxSuite chooses its build at import from `proxsuite.instructionset`; a stand-in that
    reports no AVX makes it load the portable one. That works only before ProxSuite is first
    imported: if it already is, with a vectorised build, warn, since the data then depends on
    the run.
    """
    if "proxsuite" not in sys.modules:
        stand_in = types.ModuleType("proxsuite.instructionset")
        stand_in.has_AVX512F = lambda: False  # type: ignore[attr-defined]
        stand_in.has_AVX2 = lambda: False  # type: ignore[attr-defined]
        sys.modules[stand_in.__name__] = stand_in
        try:
            import proxsuite
        finally:
            if sys.modules.get(stand_in.__name__) is stand_in:
                del sys.modules[stand_in.__name__]
        if not getattr(proxsuite, "_submodule", None):  # an install without the portable build
            del sys.modules["proxsuite"]
    import proxsuite

    loaded = getattr(getattr(proxsuite, "_submodule", None), "__name__", PORTABLE_PROXSUITE)
    if loaded != PORTABLE_PROXSUITE:
        warnings.warn(
            f"ProxSuite runs its vectorised build {loaded} (imported before factory.contact, or no portable "
            "build installed): contact steps then depend on the stack address and a job's data can change "
            "from run to run",
            RuntimeWarning,
            stacklevel=2,
        )
    return proxsuite


proxsuite = _import_proxsuite()

_BIG = 1e20


class SolverError(FactoryError, RuntimeError):
    """A step's optimisation problem could not be solved."""


@dataclass(frozen=True)
class QPSolution:
    """Primal solution and the constraint impulses (one per row, >= 0)."""

    v: np.ndarray
    impulse: np.ndarray
    iterations: int


def solve_qp(qd, b, C, e, x0=None, z0=None, eps: float = 1e-9) -> QPSolution:
    """Exact step QP with ProxSuite's dense solver, warm-started from (x0, z0) when given."""
    n, m = len(qd), len(e)
    if m == 0:
        return QPSolution(b / qd, np.zeros(0), 0)
    qp = proxsuite.proxqp.dense.QP(n, 0, m)
    qp.settings.eps_abs = eps
    qp.settings.eps_rel = 0.0
    qp.settings.verbose = False
    if x0 is not None:
        qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START
    qp.init(np.diag(qd), -b, None, None, C, -e, np.full(m, _BIG))
    if x0 is not None:
        qp.solve(np.asarray(x0, float), None, None if z0 is None else -np.asarray(z0, float))
    else:
        qp.solve()
    status = qp.results.info.status
    if status != proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED:
        raise SolverError(f"ProxSuite did not solve the contact QP: {status}")
    # ProxSuite's Lagrangian is H x + g + C'z = 0, so an active lower bound has z <= 0.
    return QPSolution(qp.results.x.copy(), np.maximum(-qp.results.z, 0.0), qp.results.info.iter)


def strictly_feasible_point(qd, C, e, margin: float) -> np.ndarray:
    """Phase 1: the smallest v (Q-norm) with C v + e >= margin, so the barrier can start there."""
    sol = solve_qp(qd, np.zeros(len(qd)), C, e - margin)
    return sol.v


@dataclass(frozen=True)
class BarrierSolution:
    """Barrier minimiser, its slacks, the Cholesky factor of the Hessian there, and iterations."""

    v: np.ndarray
    slack: np.ndarray
    chol: np.ndarray  # lower-triangular L with L L' = Hessian at v
    iterations: int


def barrier_newton(
    qd, b, C, e, kappa: float, v0=None, tol: float = 1e-10, max_iter: int = 100, alpha: float = 0.4, beta: float = 0.5
) -> BarrierSolution:
    """Damped Newton with backtracking on the log-barrier problem, from a strictly feasible v0."""
    n = len(qd)
    kq = kappa * qd
    v = np.zeros(n) if v0 is None else np.array(v0, dtype=float)
    s = C @ v + e
    if np.any(s <= 0.0):
        raise SolverError("barrier start point is not strictly feasible")
    # Move the start toward the contact-free optimum b/qd as far as stays well inside the barrier:
    # a deterministic warm start that saves Newton iterations when few contacts are active.
    dv = b / qd - v
    Cdv = C @ dv
    neg = Cdv < 0.0
    step = 1.0 if not neg.any() else min(1.0, 0.5 * float(np.min(-s[neg] / Cdv[neg])))
    v = v + step * dv
    s = s + step * Cdv
    kb = kappa * b
    Kq = np.diag(kq)
    f = 0.5 * v @ (kq * v) - kb @ v - np.sum(np.log(s))
    for it in range(max_iter):
        inv_s = 1.0 / s
        g = kq * v - kb - C.T @ inv_s
        W = C * inv_s[:, None]
        H = W.T @ W + Kq
        L, info = dpotrf(H, lower=1, clean=1)
        if info != 0:
            # A contact that starts at a gap of ~1e-17 (an object placed exactly on a surface)
            # gives 1/s^2 terms 30 orders above Kq, and rounding loses definiteness; a jitter
            # relative to the Hessian's scale restores it without changing any other step.
            L, info = dpotrf(H + (1e-12 * np.trace(H) / n) * np.eye(n), lower=1, clean=1)
            if info != 0:
                raise SolverError("barrier Hessian is not positive definite")
        dv = -dpotrs(L, g, lower=1)[0]
        decrement = -(g @ dv)
        if 0.5 * decrement < tol:
            return BarrierSolution(v, s, L, it)
        Cdv = C @ dv
        neg = Cdv < 0.0
        # Stepping at most 0.99 of the way to the nearest constraint keeps every slack positive.
        step = min(1.0, 0.99 * float(np.min(-s[neg] / Cdv[neg]))) if neg.any() else 1.0
        for _ in range(60):
            v_new = v + step * dv
            s_new = s + step * Cdv
            f_new = 0.5 * v_new @ (kq * v_new) - kb @ v_new - np.sum(np.log(s_new))
            if f_new <= f - alpha * step * decrement:
                break
            step *= beta
        else:
            raise SolverError("barrier line search failed")
        v, s, f = v_new, s_new, f_new
    raise SolverError(f"barrier Newton did not converge in {max_iter} iterations (kappa={kappa})")


MAX_QP_ITERATIONS = 300  # ProxSuite's outer iterations


def solve_dense_qp(H, g, C, lower, upper, eps: float = 1e-9) -> np.ndarray:
    """min 1/2 x'Hx + g'x  s.t.  lower <= C x <= upper, with ProxSuite's dense solver."""
    n, m = len(g), len(lower)
    qp = proxsuite.proxqp.dense.QP(n, 0, m)
    qp.settings.eps_abs = eps
    qp.settings.eps_rel = 0.0
    qp.settings.verbose = False
    # ProxSuite's infeasibility test misfires on these small, well-posed problems (du = 0 is
    # always feasible in the callers); a tiny threshold keeps it from stopping early.
    qp.settings.eps_primal_inf = 1e-14
    qp.settings.eps_dual_inf = 1e-14
    # Solved QPs of greedy plans take at most 30 outer iterations (measured on IiwaBimanual and
    # AllegroHand-Yaw, 3,500 QPs); one of a roadmap connection ran into ProxSuite's default cap
    # (10,000 outer, 8.6 M inner iterations) for 196 s and failed there anyway.
    qp.settings.max_iter = MAX_QP_ITERATIONS
    qp.init(
        np.asarray(H, float),
        np.asarray(g, float),
        None,
        None,
        np.asarray(C, float),
        np.asarray(lower, float),
        np.asarray(upper, float),
    )
    qp.solve()
    status = qp.results.info.status
    if status != proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED:
        raise SolverError(f"ProxSuite did not solve the QP: {status}")
    return qp.results.x.copy()
