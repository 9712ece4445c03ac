"""Collision checks of robot configurations against the object and each other (planner side)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factory.contact import ContactModel, clearance
from factory.contact.geometry import object_distance_local
from factory.contact.planning_model import PlanningModel, sphere_positions_many


def min_clearance(cm: ContactModel, q: np.ndarray, robot: int | None = None) -> float:
    """Smallest signed distance at q over the object pairs and robot pairs (of one robot, or all)."""
    return float(min_clearances(cm, np.asarray(q, float)[None], robot)[0])


def object_clearance(cm: ContactModel, q: np.ndarray, robot: int) -> float:
    """Smallest signed distance between one robot's spheres and the object."""
    phi_o, _ = clearance(cm.pm, q)
    return float(phi_o[cm.pm.spheres.robot == robot].min())


@dataclass(frozen=True)
class _Pairs:
    """What one clearance query of a robot (or of all) reads: the object-sphere mask and the
    sphere pairs with their radii, gathered once per planning model."""

    spheres: np.ndarray  # (S,) bool
    a: np.ndarray  # (P,) first sphere of each pair
    b: np.ndarray
    r_a: np.ndarray  # (P,) their radii
    r_b: np.ndarray


def _pairs(pm: PlanningModel, robot: int | None) -> _Pairs:
    key = ("clearance_pairs", robot)
    if key not in pm.cache:
        sp, pr = pm.spheres, pm.robot_pairs
        mask = np.ones(len(sp.radius), bool) if robot is None else sp.robot == robot
        if robot is not None:
            pr = pr[(sp.robot[pr[:, 0]] == robot) | (sp.robot[pr[:, 1]] == robot)]
        a, b = np.ascontiguousarray(pr[:, 0]), np.ascontiguousarray(pr[:, 1])
        pm.cache[key] = _Pairs(mask, a, b, sp.radius[a], sp.radius[b])
    return pm.cache[key]


def min_clearances(cm: ContactModel, qs: np.ndarray, robot: int | None = None) -> np.ndarray:
    """`min_clearance` of each configuration in qs (n, nq): the sphere centres of all of them from
    one batched kinematics pass (factory.contact.batch_kinematics), then their distances in one
    pass of array arithmetic, with no normals or witness points. A configuration's value does
    not depend on the batch it is checked in (tested), and equals the contact model's `clearance`
    to rounding (1e-16 m)."""
    pm = cm.pm
    qs = np.asarray(qs, float)
    n = len(qs)
    pairs = _pairs(pm, robot)
    centers, R, t = sphere_positions_many(pm, qs)
    local = np.matmul(centers - t[:, None], R).reshape(-1, 3)
    phi_o = object_distance_local(local, pm.scene.obj.shape).reshape(n, -1) - pm.spheres.radius
    if robot is not None:
        phi_o = phi_o[:, pairs.spheres]
    # Coordinates first (3, n, S): gathering pairs along the last axis is 3-4x faster than
    # along the middle axis of (n, S, 3) for batches of 12-50 (measured). The squares are summed
    # elementwise in a fixed order: an einsum over the coordinates rounds differently with the
    # batch's size, and a configuration's clearance must not depend on its batch.
    ct = np.ascontiguousarray(centers.transpose(2, 0, 1))
    d = ct[:, :, pairs.a] - ct[:, :, pairs.b]
    gap = (np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) - pairs.r_a) - pairs.r_b
    return np.minimum(phi_o.min(axis=1, initial=np.inf), gap.min(axis=1, initial=np.inf))


def first_failure(fails, n: int, block: int = 12) -> int | None:
    """The first index in [0, n) that fails, or None; `fails(lo, hi)` tests indices lo..hi-1 at
    once (a bool array). Blocks keep the early exit of a one-by-one loop for a line that hits
    something near its start."""
    for lo in range(0, n, block):
        bad = np.flatnonzero(fails(lo, min(n, lo + block)))
        if len(bad):
            return lo + int(bad[0])
    return None
