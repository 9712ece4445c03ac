"""Signed distances of the primitives, against brute force over sampled surface points."""

import numpy as np

from factory.contact.geometry import point_box_local, point_cylinder_local, sphere_sphere


def _cylinder_surface(R, hh, n=200_000, seed=0):
    rng = np.random.default_rng(seed)
    th = rng.uniform(0, 2 * np.pi, n)
    side = np.column_stack([R * np.cos(th), R * np.sin(th), rng.uniform(-hh, hh, n)])
    r = R * np.sqrt(rng.uniform(0, 1, n))
    caps = np.column_stack([r * np.cos(th), r * np.sin(th), np.where(rng.random(n) < 0.5, hh, -hh)])
    return np.vstack([side, caps])


def test_point_cylinder_distance_matches_brute_force():
    R, hh = 0.3, 0.15
    surf = _cylinder_surface(R, hh)
    rng = np.random.default_rng(1)
    p = rng.uniform(-0.5, 0.5, (300, 3))
    phi, n, closest = point_cylinder_local(p, R, hh)
    brute = np.min(np.linalg.norm(p[:, None, :] - surf[None, ::50, :], axis=2), axis=1)
    inside = (np.linalg.norm(p[:, :2], axis=1) < R) & (np.abs(p[:, 2]) < hh)
    np.testing.assert_allclose(np.abs(phi), brute, atol=0.01)
    assert np.all((phi < 0) == inside)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)
    np.testing.assert_allclose(closest + phi[:, None] * n, p, atol=1e-12)  # p = closest + phi n


def test_point_box_distance():
    h = np.array([0.03, 0.03, 0.03])
    p = np.array([[0.1, 0, 0], [0.0, 0.0, -0.05], [0.05, 0.05, 0.0], [0.01, 0.0, 0.0]])
    phi, n, closest = point_box_local(p, h)
    np.testing.assert_allclose(phi, [0.07, 0.02, np.hypot(0.02, 0.02), -0.02])
    np.testing.assert_allclose(n[0], [1, 0, 0])
    np.testing.assert_allclose(n[1], [0, 0, -1])
    np.testing.assert_allclose(n[3], [1, 0, 0])
    np.testing.assert_allclose(closest + phi[:, None] * n, p, atol=1e-12)


def test_sphere_sphere_witness_points():
    phi, n, pa, pb = sphere_sphere(np.array([[1.0, 0, 0]]), np.array([0.2]), np.zeros((1, 3)), np.array([0.3]))
    np.testing.assert_allclose(phi, [0.5])
    np.testing.assert_allclose(n, [[1, 0, 0]])
    np.testing.assert_allclose(pa, [[0.8, 0, 0]])
    np.testing.assert_allclose(pb, [[0.3, 0, 0]])
