"""Regrasp transits: collision-free joint-space motion to a new grasp with the object held still.

A path is a list of waypoints joined by straight lines, so a linear command ramp between waypoints
executes exactly what was checked. Candidates, first free one wins:
1. leave the old contact (open the elbows and/or turn the first joints away from the object),
   then go to the new grasp the way the sampler found it: its far pose (first joints at the sweep
   start), its near pose (swept to the object), then close the elbows;
2. the same ending after a straight line from the start;
3. a straight line, or lines through a retreat toward the park pose;
4. RRT-Connect to the near pose, then the close.
Clearance: legs that leave the start or finish at the grasp may come as close as their ends are;
every other leg keeps `margin`, because in execution the object is not exactly where the plan
left it and an arm sliding along its surface drags it (measured: demos rejected for that). A
straight line may only come close within `approach_radius` of its ends.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factory.contact import ContactModel
from factory.errors import BadConfig, require_positive
from factory.planning.collision import first_failure, min_clearance, min_clearances
from factory.planning.grasp import Grasp, robot_slices
from factory.planning.plan_contact import padded_limits
from factory.tasks import Task


@dataclass(frozen=True)
class TransitConfig:
    """Retreats, clearances and the fallback search's budget."""

    retreats: tuple[float, ...] = (0.5, 1.0)  # fractions of the way to the park pose
    retreat_step: float = 0.05  # rad per gradient step of the retreat
    retreat_steps: int = 30
    margin: float = 0.015  # m of clearance away from the ends
    approach_radius: float = 0.4  # rad (max-norm) around each end where the margin is waived
    resolution: float = 0.02  # rad between collision checks on a line
    rrt_iterations: int = 300
    rrt_step: float = 0.2  # rad
    limit_padding: float = 0.05

    def __post_init__(self):
        require_positive(self, "retreat_step", "retreat_steps", "resolution", "rrt_iterations", "rrt_step")
        if self.margin < 0 or self.approach_radius < 0 or self.limit_padding < 0:
            raise BadConfig("TransitConfig.margin, approach_radius and limit_padding must be non-negative")
        if not all(0 < r <= 1 for r in self.retreats):
            raise BadConfig(f"TransitConfig.retreats must be fractions in (0, 1], got {self.retreats}")


class _Checker:
    """Clearance tests of configurations on the way from `start` to `goal`."""

    def __init__(self, cm: ContactModel, q_obj, start, goal, cfg: TransitConfig):
        self.cm, self.q_obj, self.start, self.goal, self.cfg = cm, q_obj, start, goal, cfg
        ends = min(self.clearance(start), self.clearance(goal))
        self.relax = min(0.0, ends) - 1e-4

    def clearance(self, x) -> float:
        return min_clearance(self.cm, np.concatenate([self.q_obj, x]))

    def clearances(self, xs: np.ndarray) -> np.ndarray:
        """`clearance` of each row of xs, in one batched check (the same values)."""
        return min_clearances(self.cm, np.hstack([np.broadcast_to(self.q_obj, (len(xs), len(self.q_obj))), xs]))

    def free(self, x, relaxed: bool | None = None) -> bool:
        """relaxed: True/False forces the floor; None relaxes only near the ends."""
        if relaxed is None:
            relaxed = min(np.max(np.abs(x - self.start)), np.max(np.abs(x - self.goal))) < self.cfg.approach_radius
        return self.clearance(x) >= (self.relax if relaxed else self.cfg.margin)

    def line(self, a, b, relaxed: bool | None = None) -> bool:
        """Every point at `resolution` from a to b is free (checked in blocks: the same verdict
        as one point at a time, at a third of the cost per point)."""
        n = max(1, int(np.ceil(np.max(np.abs(b - a)) / self.cfg.resolution)))
        pts = a + (b - a) * (np.arange(n + 1) / n)[:, None]
        if relaxed is None:
            near = np.minimum(np.abs(pts - self.start).max(axis=1), np.abs(pts - self.goal).max(axis=1))
            floor = np.where(near < self.cfg.approach_radius, self.relax, self.cfg.margin)
        else:
            floor = np.full(n + 1, self.relax if relaxed else self.cfg.margin)

        def fails(lo: int, hi: int) -> np.ndarray:
            q = np.hstack([np.broadcast_to(self.q_obj, (hi - lo, len(self.q_obj))), pts[lo:hi]])
            return min_clearances(self.cm, q) < floor[lo:hi]

        return first_failure(fails, n + 1) is None

    def path(self, path, leave: int = 0, arrive: int = 0) -> bool:
        """The first `leave` and last `arrive` legs are relaxed; the rest keep the margin (or, with
        both 0, the near-the-ends rule applies)."""
        legs = list(zip(path[:-1], path[1:]))
        for i, (a, b) in enumerate(legs):
            relaxed = None if leave == arrive == 0 else (i < leave or i >= len(legs) - arrive)
            if not self.line(a, b, relaxed):
                return False
        return True


def set_joint(task: Task, cm: ContactModel, r: np.ndarray, k: int, end: int) -> np.ndarray:
    """Every arm's k-th joint set to its grasp-sweep value `end` (0: the away start, 1: the far end)."""
    assert task.grasp_sweeps is not None, f"task {task.name} has no grasp sweeps"
    out = r.copy()
    for sl in robot_slices(cm):
        out[sl.start + k] = task.grasp_sweeps[sl.start + k, end]
    return out


def retreat(check: _Checker, start: np.ndarray, lo, hi, cfg: TransitConfig) -> list[np.ndarray]:
    """Small joint steps up the clearance gradient (finite differences) until the arms stand
    `2 margin` clear of everything: a way out of a contact that no fixed retreat direction gives."""
    x, out = start.copy(), []
    c = check.clearance(x)
    for _ in range(cfg.retreat_steps):
        if c >= 2 * cfg.margin:
            break
        eps = 1e-3
        grad = (check.clearances(np.clip(x + eps * np.eye(len(x)), lo, hi)) - c) / eps  # one batched check
        if not np.any(grad):
            break
        x = np.clip(x + cfg.retreat_step * grad / np.max(np.abs(grad)), lo, hi)
        c_new = check.clearance(x)
        if c_new <= c:
            break
        out.append(x.copy())
        c = c_new
    return out


def plan_transit(
    cm: ContactModel,
    task: Task,
    q_obj: np.ndarray,
    start: np.ndarray,
    grasp: Grasp,
    rng: np.random.Generator,
    cfg: TransitConfig = TransitConfig(),
) -> list[np.ndarray] | None:
    """Waypoints start, ..., grasp.q of a collision-free robot path, or None."""
    lo, hi = padded_limits(cm, cfg.limit_padding)
    goal = grasp.q
    check = _Checker(cm, q_obj, start, goal, cfg)
    arrive = [grasp.far, grasp.near, goal]
    opened = np.clip(set_joint(task, cm, start, 1, 0), lo, hi)  # elbows open
    away = np.clip(set_joint(task, cm, start, 0, 0), lo, hi)  # first joints turned away
    both = np.clip(set_joint(task, cm, opened, 0, 0), lo, hi)
    structured = [
        [start] + retreat(check, start, lo, hi, cfg) + arrive,
        [start, opened, both] + arrive,
        [start, away] + arrive,
        [start, away, both] + arrive,
        [start, opened] + arrive,
        [start] + arrive,
    ]
    for path in structured:
        if len(path) > 3 and check.path(path, leave=max(1, len(path) - 4), arrive=2):
            return _dedupe(path)
    plain = [[start, goal]]
    for lam in cfg.retreats:
        plain.append(
            [
                start,
                np.clip(start + lam * (task.park - start), lo, hi),
                np.clip(goal + lam * (task.park - goal), lo, hi),
                goal,
            ]
        )
    for path in plain:
        if check.path(path):
            return _dedupe(path)
    if not check.line(grasp.near, goal, relaxed=True):
        return None
    path = _rrt_connect(check, start, grasp.near, lo, hi, rng, cfg)
    return None if path is None else _dedupe(_shortcut(check, path, rng) + [goal])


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


def _rrt_connect(check: _Checker, start, goal, lo, hi, rng, cfg):
    """Bidirectional RRT in joint space (max-norm steps), trees grown alternately."""
    trees = [([start], [-1]), ([goal], [-1])]

    def extend(tree, target):
        nodes, parents = tree
        i = int(np.argmin(np.max(np.abs(np.asarray(nodes) - target), axis=1)))
        new = _steer(nodes[i], target, cfg.rrt_step)
        if check.line(nodes[i], new):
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
                path = _branch(a, k)[::-1] + _branch(b, j)[1:]
                return path if it % 2 == 0 else path[::-1]
    return None


def _branch(tree, k):
    nodes, parents = tree
    out = []
    while k >= 0:
        out.append(nodes[k])
        k = parents[k]
    return out  # from node k back to the root


def _shortcut(check: _Checker, path, rng, tries: int = 50):
    """Random shortcutting: replace a sub-path by a straight line where that line is free."""
    path = list(path)
    for _ in range(tries):
        if len(path) < 3:
            break
        i, j = sorted(rng.choice(len(path), 2, replace=False))
        if j - i > 1 and check.line(path[i], path[j]):
            path = path[: i + 1] + path[j:]
    return path
