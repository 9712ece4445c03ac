"""The quasi-dynamic contact model checked against itself: gradients, limits, physics, input checks."""

import numpy as np
import pytest

from factory.contact import InvalidInput
from factory.contact.planning_model import sphere_positions


def fd_B(cm, q, u, eps=1e-5, **kw):
    B = np.zeros((cm.nv, cm.n_robot))
    for i in range(cm.n_robot):
        du = np.zeros(cm.n_robot)
        du[i] = eps
        qp = cm.smoothed_step(q, u + du, **kw).q_next
        qm = cm.smoothed_step(q, u - du, **kw).q_next
        B[:, i] = cm.pm.difference(qm, qp) / (2 * eps)
    return B


@pytest.mark.parametrize("kappa", [100.0, 1000.0])
def test_B_matches_finite_differences(cm, squeeze, kappa):
    q, u = squeeze
    r = cm.smoothed_step(q, u, kappa=kappa)
    assert np.abs(r.B[:3]).max() > 0.05  # the object really is coupled to the arms here
    np.testing.assert_allclose(r.B, fd_B(cm, q, u, kappa=kappa), atol=2e-5)


def test_B_matches_finite_differences_random_contacts(cm):
    rng = np.random.default_rng(7)
    lo, hi = cm.lower, cm.upper
    checked = 0
    while checked < 3:
        q = np.concatenate(
            [
                [0.65 + rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(-3, 3)],
                rng.uniform(0.6 * lo, 0.6 * hi),
            ]
        )
        c = cm.detect(q)
        if len(c) == 0 or c.phi.min() < 0.005:
            continue  # want pairs inside the tolerance, none penetrating
        u = np.clip(q[3:] + rng.normal(0, 0.1, cm.n_robot), lo, hi)
        r = cm.smoothed_step(q, u)
        np.testing.assert_allclose(r.B, fd_B(cm, q, u), atol=5e-5)
        checked += 1


def test_drift_is_the_linear_model_at_zero_command_displacement(cm, squeeze):
    q, u = squeeze
    r = cm.smoothed_step(q, u)
    q_pred = cm.pm.integrate(r.c, r.B @ (u - q[3:]))
    np.testing.assert_allclose(q_pred, r.q_next, atol=1e-12)
    # linearised at the nominal command u = q_a, c is the smoothed step itself: c = f(q, q_a)
    at_rest = cm.smoothed_step(q, q[3:])
    np.testing.assert_allclose(at_rest.c, at_rest.q_next, atol=1e-12)
    assert np.linalg.norm(at_rest.c[:3] - q[:3]) > 1e-4  # the barrier's drift pushes the object


def test_smoothed_step_converges_to_exact_step(cm, squeeze):
    q, u = squeeze
    exact = cm.exact_step(q, u)
    errs = [np.linalg.norm(cm.smoothed_step(q, u, kappa=k).q_next - exact.q_next) for k in (1e2, 1e3, 1e4, 1e5, 1e6)]
    assert all(b < a for a, b in zip(errs, errs[1:])), errs
    assert errs[0] > 1e-4  # smoothing at kappa = 100 is visible ...
    assert errs[-1] < 1e-6  # ... and gone as kappa grows


def test_away_from_contact_robot_block_is_identity(cm, arms_away):
    q = arms_away
    assert len(cm.detect(q)) == 0
    u = q[3:] + np.linspace(-0.1, 0.1, cm.n_robot)
    r = cm.smoothed_step(q, u)
    np.testing.assert_allclose(r.B[3:], np.eye(cm.n_robot), atol=1e-12)
    np.testing.assert_allclose(r.B[:3], 0.0, atol=1e-12)
    np.testing.assert_allclose(r.q_next[:3], q[:3], atol=1e-12)  # the object does not move
    np.testing.assert_allclose(r.q_next[3:], u, atol=1e-12)  # the robot reaches the command


def _object_beyond_tip(cm, q, gap):
    """Place the cylinder on the line of the right arm, `gap` beyond its last sphere."""
    P = sphere_positions(cm.pm, q)
    tip = cm.pm.spheres.names.index("iiwa_right/link_7/0")
    base = np.array([0.0, -0.406, P[tip, 2]])
    d = (P[tip] - base)[:2] / np.linalg.norm((P[tip] - base)[:2])
    R = cm.scene.obj.shape.radius
    centre = P[tip, :2] + d * (cm.pm.spheres.radius[tip] + R + gap)
    q = q.copy()
    q[:2] = centre
    return q, d


def test_force_at_a_distance_inside_tolerance_only(cm, arms_away):
    tol = cm.params.detection_tolerance
    q_in, d = _object_beyond_tip(cm, arms_away, gap=0.5 * tol)
    c = cm.detect(q_in)
    assert len(c) > 0 and c.phi.min() > 0.05  # inside the tolerance, clearly not touching
    r = cm.smoothed_step(q_in, q_in[3:])
    assert np.abs(r.B[:3]).max() > 1e-3
    q_out, _ = _object_beyond_tip(cm, arms_away, gap=1.5 * tol)
    assert len(cm.detect(q_out)) == 0
    r = cm.smoothed_step(q_out, q_out[3:])
    np.testing.assert_array_equal(r.B[:3], 0.0)


def test_push_moves_cylinder_in_push_direction_without_penetration(cm, task):
    from factory.sim.push import push_start

    q = push_start(task, seed=1)
    j = task.scene.joint_names().index("iiwa_right/joint_1")
    start = q.copy()
    for _ in range(10):
        u = q[3:].copy()
        u[j] += 0.03
        r = cm.exact_step(q, u)
        # impulses are non-negative along every ray, so forces lie in the friction pyramid
        assert r.impulses.min() >= -1e-9
        if len(r.contacts):
            n = r.contacts.normal
            fn = np.einsum("mk,mk->m", r.forces, n)
            ft = np.linalg.norm(r.forces - fn[:, None] * n, axis=1)
            assert np.all(ft <= r.contacts.mu * fn + 1e-6)
        # quasi-dynamic force balance: Q v - b = C' beta
        prob = cm.problem(q, u, r.contacts)
        np.testing.assert_allclose(np.diag(prob.qd) @ r.v - prob.b, prob.C.T @ r.z, atol=1e-6)
        # every pair's gap, linearised at q as the model is, stays open to the solver tolerance
        gap_rate = np.einsum("mk,mkv,v->m", r.contacts.normal, r.contacts.jac, r.v)
        assert np.all(r.contacts.phi + cm.params.h * gap_rate > -1e-7)
        q = r.q_next
        # the true geometry differs from that only at second order in the step (curved surfaces)
        assert cm.detect(q).phi.min() > -5e-4
    dy = q[1] - start[1]
    assert dy > 0.05  # the right arm sweeps toward +y and so does the cylinder
    assert abs(q[0] - start[0]) < 0.5 * dy


def test_bad_input_is_refused_with_a_clear_message(cm, squeeze):
    q, u = squeeze
    bad = q.copy()
    bad[4] = np.nan
    with pytest.raises(InvalidInput, match="non-finite.*4"):
        cm.smoothed_step(bad, u)
    with pytest.raises(InvalidInput, match=r"command u must have shape \(6,\)"):
        cm.exact_step(q, u[:5])
    far = q.copy()
    far[4] = 2.5  # iiwa_left/joint_4 is limited to +-2.0944
    with pytest.raises(InvalidInput, match="iiwa_left/joint_4"):
        cm.smoothed_step(far, u)
    with pytest.raises(InvalidInput, match="iiwa_right/joint_6"):
        cm.exact_step(q, np.r_[u[:5], 3.0])
    with pytest.raises(InvalidInput, match="configuration q must have shape"):
        cm.detect(q[:8])
    with pytest.raises(InvalidInput, match="kappa"):
        cm.smoothed_step(q, u, kappa=-1.0)


def test_penetrating_start_is_handled_by_phase_one(cm, squeeze):
    q, u = squeeze
    c = cm.detect(q)
    k = int(np.argmin(c.phi))
    q2 = q.copy()
    q2[:2] -= c.normal[k, :2] * (c.phi[k] + 0.01)  # move the object 1 cm into the closest sphere
    assert cm.detect(q2).phi.min() < 0
    r = cm.smoothed_step(q2, q2[3:])
    assert np.all(np.isfinite(r.B))
    assert cm.detect(r.q_next).phi.min() > cm.detect(q2).phi.min()  # the barrier pushes bodies apart


def test_exact_step_warm_start_gives_same_answer(cm, squeeze):
    q, u = squeeze
    cold = cm.exact_step(q, u)
    warm = cm.exact_step(q, u, warm_start=cold)
    np.testing.assert_allclose(warm.q_next, cold.q_next, atol=1e-7)


def test_object_fixed_keeps_object_still(cm, squeeze):
    q, u = squeeze
    for r in (cm.exact_step(q, u, object_fixed=True), cm.smoothed_step(q, u, object_fixed=True)):
        np.testing.assert_array_equal(r.q_next[:3], q[:3])
        assert cm.detect(r.q_next).phi.min() > -1e-6
