"""Signed distances between primitives, vectorised over pairs.

Every function returns (phi, normal, p_a, p_b): signed distance (negative when penetrating), the
unit normal pointing from body B to body A, and the witness points on A and on B (world frame).
Robot geometry is all spheres, so sphere-sphere, sphere-cylinder and sphere-box cover the tasks.
"""

from __future__ import annotations

import numpy as np

from factory.contact.scene import Box, Cylinder

_EPS = 1e-12


def sphere_sphere(c_a, r_a, c_b, r_b):
    """Spheres A (centres c_a, radii r_a) against spheres B."""
    d = c_a - c_b
    dist = np.linalg.norm(d, axis=-1)
    n = np.where(dist[:, None] > _EPS, d / np.maximum(dist, _EPS)[:, None], np.array([1.0, 0.0, 0.0]))
    return dist - r_a - r_b, n, c_a - r_a[:, None] * n, c_b + r_b[:, None] * n


def cross(a, b):
    """Cross product over the last axis (broadcasting); cheaper than np.cross for small arrays."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def point_cylinder_local(p, radius: float, half_height: float):
    """Signed distance, outward normal and closest surface point of points p to a z-axis cylinder."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    rho = np.sqrt(x * x + y * y)
    inv = 1.0 / np.maximum(rho, _EPS)
    rx = np.where(rho > _EPS, x * inv, 1.0)
    ry = np.where(rho > _EPS, y * inv, 0.0)
    d_side = rho - radius  # > 0 outside the mantle
    d_cap = np.abs(z) - half_height  # > 0 above or below the caps
    # Mantle case for every point, then patch the points nearer a cap or the rim.
    phi = d_side.copy()
    zeros = np.zeros_like(x)
    n = np.column_stack([rx, ry, zeros])
    closest = np.column_stack([radius * rx, radius * ry, z])
    other = d_cap > np.minimum(d_side, 0.0)
    if other.any():
        sz = np.where(z >= 0.0, 1.0, -1.0)
        rim = other & (d_side > 0) & (d_cap > 0)
        cap = other & ~rim & (d_cap > d_side)
        phi[cap] = d_cap[cap]
        n[cap] = 0.0
        n[cap, 2] = sz[cap]
        closest[cap, :2] = p[cap, :2]
        closest[cap, 2] = sz[cap] * half_height
        if rim.any():
            edge = np.column_stack([radius * rx[rim], radius * ry[rim], sz[rim] * half_height])
            diff = p[rim] - edge
            dist = np.linalg.norm(diff, axis=1)
            phi[rim] = dist
            n[rim] = diff / np.maximum(dist, _EPS)[:, None]
            closest[rim] = edge
    return phi, n, closest


def point_box_local(p, half_size):
    """Signed distance, outward normal and closest surface point of points p to an origin box."""
    h = np.asarray(half_size, float)
    q = np.abs(p) - h
    sign = np.where(p >= 0.0, 1.0, -1.0)
    outside = np.maximum(q, 0.0)
    dist_out = np.linalg.norm(outside, axis=1)
    inside = dist_out <= _EPS
    phi = np.where(inside, q.max(axis=1), dist_out)
    closest = np.clip(p, -h, h)
    n = np.zeros_like(p)
    out = ~inside
    n[out] = (p[out] - closest[out]) / dist_out[out, None]
    if inside.any():
        k = np.argmax(q[inside], axis=1)
        rows = np.nonzero(inside)[0]
        n[rows, k] = sign[rows, k]
        closest[rows, k] = sign[rows, k] * h[k]
    return phi, n, closest


def sphere_shape(centers, radii, R, t, shape):
    """Spheres (A) against one cylinder or box (B) posed at rotation R and origin t."""
    local = (centers - t) @ R  # R^T (c - t) row-wise
    if isinstance(shape, Cylinder):
        phi, n_l, c_l = point_cylinder_local(local, shape.radius, 0.5 * shape.height)
    elif isinstance(shape, Box):
        phi, n_l, c_l = point_box_local(local, 0.5 * np.asarray(shape.size))
    else:
        raise TypeError(f"no distance function for {type(shape).__name__}")
    n = n_l @ R.T
    p_b = c_l @ R.T + t
    return phi - radii, n, centers - radii[:, None] * n, p_b


def cylinder_distance_local(p, radius: float, half_height: float) -> np.ndarray:
    """The signed distance of `point_cylinder_local` alone, by the same arithmetic (the same
    values to the bit), without normals or closest points: the collision checker's hot path."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    rho = np.sqrt(x * x + y * y)
    d_side = rho - radius
    d_cap = np.abs(z) - half_height
    phi = d_side.copy()
    other = d_cap > np.minimum(d_side, 0.0)
    if other.any():
        rim = other & (d_side > 0) & (d_cap > 0)
        cap = other & ~rim & (d_cap > d_side)
        phi[cap] = d_cap[cap]
        if rim.any():
            xr, yr, zr, rr = x[rim], y[rim], z[rim], rho[rim]
            inv = 1.0 / np.maximum(rr, _EPS)
            rx = np.where(rr > _EPS, xr * inv, 1.0)
            ry = np.where(rr > _EPS, yr * inv, 0.0)
            sz = np.where(zr >= 0.0, 1.0, -1.0)
            edge = np.column_stack([radius * rx, radius * ry, sz * half_height])
            phi[rim] = np.linalg.norm(p[rim] - edge, axis=1)
    return phi


def box_distance_local(p, half_size) -> np.ndarray:
    """The signed distance of `point_box_local` alone, by the same arithmetic."""
    q = np.abs(p) - np.asarray(half_size, float)
    dist_out = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return np.where(dist_out <= _EPS, q.max(axis=1), dist_out)


def object_distance_local(local, shape) -> np.ndarray:
    """Signed distances of points in the object's frame to its surface (a cylinder or a box)."""
    if isinstance(shape, Cylinder):
        return cylinder_distance_local(local, shape.radius, 0.5 * shape.height)
    if isinstance(shape, Box):
        return box_distance_local(local, 0.5 * np.asarray(shape.size))
    raise TypeError(f"no distance function for {type(shape).__name__}")


def sphere_shape_distance(centers, radii, R, t, shape) -> np.ndarray:
    """The signed distances of `sphere_shape` alone (the same values)."""
    return object_distance_local((centers - t) @ R, shape) - radii
