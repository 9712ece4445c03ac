"""Regrasp transits: collision-free joint-space motion to a new grasp with the object held still.

First a straight line, then lines through a retreat toward the park pose, and if those collide a
small RRT-Connect in joint space; the path is a list of waypoints joined by straight lines, all
of them checked, so a linear command ramp between waypoints executes exactly what was checked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factory.contact import ContactModel
from factory.planning.collision import min_clearance, segment_is_free
from factory.planning.plan_contact import padded_limits
from factory.tasks import Task


@dataclass(frozen=True)
class TransitConfig:
    """Retreat fractions and the fallback search's budget."""

    retreats: tuple[float, ...] = (0.25, 0.5, 1.0)  # fractions of the way to the park pose
    resolution: float = 0.02  # rad between collision checks on a line
    rrt_iterations: int = 300
    rrt_step: float = 0.2  # rad
    limit_padding: float = 0.05
    margin: float = 0.03  # m of clearance kept on the middle legs of a retreat path


def _free_path(cm, q_obj, path, cfg) -> bool:
    """Every leg is free; legs that neither leave the old grasp nor reach the new one keep a margin,
    because in execution the object is not exactly where the plan left it."""
    legs = list(zip(path[:-1], path[1:]))
    relax = _end_floor(cm, q_obj, path[0], path[-1])
    return all(segment_is_free(cm, q_obj, a, b, cfg.resolution,
                               floor=cfg.margin if 0 < i < len(legs) - 1 else relax)
               for i, (a, b) in enumerate(legs))


def _end_floor(cm, q_obj, start, goal) -> float:
    """Clearance the legs touching the path's ends must keep: 0, or as deep as an end already is
    (the arm leaving a squeeze starts a fraction of a millimetre inside the object)."""
    ends = min(min_clearance(cm, np.concatenate([q_obj, start])), min_clearance(cm, np.concatenate([q_obj, goal])))
    return min(0.0, ends) - 1e-4


def plan_transit(cm: ContactModel, task: Task, q_obj: np.ndarray, start: np.ndarray, goal: np.ndarray,
                 rng: np.random.Generator, cfg: TransitConfig = TransitConfig()) -> list[np.ndarray] | None:
    """Waypoints start, ..., goal of a collision-free robot path, or None."""
    lo, hi = padded_limits(cm, cfg.limit_padding)
    candidates = [[start, goal]]
    for lam in cfg.retreats:
        ra = np.clip(start + lam * (task.park - start), lo, hi)
        rb = np.clip(goal + lam * (task.park - goal), lo, hi)
        candidates.append([start, ra, rb, goal])
    for path in candidates:
        if _free_path(cm, q_obj, path, cfg):
            return _dedupe(path)
    path = _rrt_connect(cm, q_obj, start, goal, lo, hi, rng, cfg)
    return None if path is None else _dedupe(_shortcut(cm, q_obj, path, rng, cfg))


def _dedupe(path):
    out = [path[0]]
    for p in path[1:]:
        if np.max(np.abs(p - out[-1])) > 1e-9:
            out.append(p)
    return out


def _steer(a, b, step):
    d = b - a
    n = np.max(np.abs(d))
    return b if n <= step else a + d * (step / n)


def _rrt_connect(cm, q_obj, start, goal, lo, hi, rng, cfg):
    """Bidirectional RRT in joint space (max-norm steps), trees grown alternately."""
    trees = [([start], [-1]), ([goal], [-1])]
    relax = _end_floor(cm, q_obj, start, goal)

    def free(x):
        return min_clearance(cm, np.concatenate([q_obj, x])) > 0.0

    def extend(tree, target):
        nodes, parents = tree
        i = int(np.argmin([np.max(np.abs(n - target)) for n in nodes]))
        new = _steer(nodes[i], target, cfg.rrt_step)
        if free(new) and segment_is_free(cm, q_obj, nodes[i], new, cfg.resolution, relax):
            nodes.append(new)
            parents.append(i)
            return len(nodes) - 1
        return None

    for it in range(cfg.rrt_iterations):
        a, b = trees[it % 2], trees[1 - it % 2]
        k = extend(a, rng.uniform(lo, hi))
        if k is None:
            continue
        target = a[0][k]
        while True:  # connect: grow b toward the new node until it is reached or blocked
            j = extend(b, target)
            if j is None:
                break
            if np.max(np.abs(b[0][j] - target)) < 1e-12:
                pa, pb = _branch(a, k), _branch(b, j)
                path = pa[::-1] + pb[1:]
                return path if it % 2 == 0 else path[::-1]
    return None


def _branch(tree, k):
    nodes, parents = tree
    out = []
    while k >= 0:
        out.append(nodes[k])
        k = parents[k]
    return out  # from node k back to the root


def _shortcut(cm, q_obj, path, rng, cfg, tries: int = 50):
    """Random shortcutting: replace a sub-path by a straight line where that line is free."""
    path = list(path)
    for _ in range(tries):
        if len(path) < 3:
            break
        i, j = sorted(rng.choice(len(path), 2, replace=False))
        if j - i > 1 and segment_is_free(cm, q_obj, path[i], path[j], cfg.resolution,
                                         _end_floor(cm, q_obj, path[0], path[-1])):
            path = path[:i + 1] + path[j:]
    return path
