"""Collision checks of robot configurations against the object and each other (planner side)."""

from __future__ import annotations

import numpy as np

from factory.contact import ContactModel, clearance


def min_clearance(cm: ContactModel, q: np.ndarray, robot: int | None = None) -> float:
    """Smallest signed distance at q over the object pairs and robot pairs (of one robot, or all)."""
    phi_o, gap = clearance(cm.pm, q)
    if robot is not None:
        sp = cm.pm.spheres.robot
        pr = cm.pm.robot_pairs
        phi_o = phi_o[sp == robot]
        gap = gap[(sp[pr[:, 0]] == robot) | (sp[pr[:, 1]] == robot)]
    return float(min(phi_o.min(initial=np.inf), gap.min(initial=np.inf)))


def object_clearance(cm: ContactModel, q: np.ndarray, robot: int) -> float:
    """Smallest signed distance between one robot's spheres and the object."""
    phi_o, _ = clearance(cm.pm, q)
    return float(phi_o[cm.pm.spheres.robot == robot].min())
