"""SampleGrasp: a collision-free arm configuration just short of contact with the object.

Per arm, with the other arms parked, the reference sweep-and-bisect: draw the distal joints, sweep
the first joint toward the object until it collides and bisect back to the last free angle, then
close the second joint toward the object as far as stays free ("envelop"). Arms are then paired
at random until a pair is free of each other.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factory.contact import ContactModel
from factory.errors import BadConfig, require_positive
from factory.planning.collision import first_failure, min_clearance, min_clearances, object_clearance
from factory.tasks import Task


@dataclass(frozen=True)
class GraspConfig:
    """Sampler sizes and tolerances (the reference's values)."""

    tries_per_arm: int = 5
    sweep_samples: int = 11
    sweep_tolerance: float = 0.05  # rad, bisection of the first joint
    envelop_tolerance: float = 0.01  # rad, bisection of the second joint
    envelop_step: float = 0.05  # rad between checks while closing the second joint
    pair_tries: int = 20
    max_gap: float = 0.05  # m; a grasp must come this close to the object
    min_gap: float = 0.002  # m; and stay this far away, so the transit ends free

    def __post_init__(self):
        require_positive(
            self,
            "tries_per_arm",
            "sweep_samples",
            "sweep_tolerance",
            "envelop_tolerance",
            "envelop_step",
            "pair_tries",
            "max_gap",
        )
        if not 0 <= self.min_gap < self.max_gap:
            raise BadConfig(f"GraspConfig needs 0 <= min_gap < max_gap, got {self.min_gap}, {self.max_gap}")


def robot_slices(cm: ContactModel) -> list[slice]:
    """Index range of each robot's actuated joints in the planner's robot vector."""
    out, k = [], 0
    for robot in cm.scene.robots:
        n = len(robot.actuated())
        out.append(slice(k, k + n))
        k += n
    return out


def _bisect(free_at, a: float, b: float, tol: float) -> float:
    """Last free value between a (free) and b (not free)."""
    while abs(b - a) > tol:
        m = 0.5 * (a + b)
        a, b = (m, b) if free_at(m) else (a, m)
    return a


@dataclass(frozen=True)
class Grasp:
    """Robot joints near contact, and the way the sampler reached them (free by construction)."""

    q: np.ndarray  # (n_robot,) the grasp
    far: np.ndarray  # (n_robot,) first joints at their sweep start, distal joints as drawn
    near: np.ndarray  # (n_robot,) first joints at the swept contact angle, second joints still open
    # The object's pose when the grasp closes, where it differs from the pose it was released at
    # (a hand lets go and the cube settles on the palm first); None: held still.
    q_obj: np.ndarray | None = None

    def object_pose(self, released: np.ndarray) -> np.ndarray:
        return released if self.q_obj is None else self.q_obj


def sample_arm(
    cm: ContactModel,
    task: Task,
    q_obj: np.ndarray,
    robot: int,
    rng: np.random.Generator,
    cfg: GraspConfig = GraspConfig(),
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """One arm's near-contact joints (others parked) with its far and near approach poses, or None."""
    assert task.grasp_sweeps is not None and task.park is not None, f"task {task.name} has no grasp sweeps"
    sl = robot_slices(cm)[robot]
    sweeps = task.grasp_sweeps[sl]
    base = task.park.copy()
    arm = np.array([rng.uniform(min(r), max(r)) for r in sweeps])
    arm[0] = sweeps[0, 0]

    def clear(a):
        r = base.copy()
        r[sl] = a
        q = np.concatenate([q_obj, r])
        return min_clearance(cm, q, robot) > cfg.min_gap

    def with_joint(j, value):
        a = arm.copy()
        a[j] = value
        return a

    def first_hit(j: int, values: np.ndarray) -> int | None:
        """The first k >= 1 at which joint j set to values[k] is not clear (values[0] is)."""

        def fails(lo: int, hi: int) -> np.ndarray:
            r = np.repeat(base[None], hi - lo, axis=0)
            r[:, sl] = arm
            r[:, sl.start + j] = values[1 + lo : 1 + hi]
            q = np.hstack([np.broadcast_to(q_obj, (hi - lo, len(q_obj))), r])
            return ~(min_clearances(cm, q, robot) > cfg.min_gap)

        k = first_failure(fails, len(values) - 1)
        return None if k is None else k + 1

    if not clear(arm):
        return None
    far = arm.copy()
    grid = np.linspace(sweeps[0, 0], sweeps[0, 1], cfg.sweep_samples)
    hit = first_hit(0, grid)
    if hit is None:
        return None  # the sweep never meets the object
    arm[0] = _bisect(lambda v: clear(with_joint(0, v)), grid[hit - 1], grid[hit], cfg.sweep_tolerance)
    near = arm.copy()
    # Close the second joint toward its end, walking (not jumping: a free end can lie beyond the
    # object, the elbow having passed through it) and bisecting at the first collision.
    end = sweeps[1, 1]
    walk = np.linspace(arm[1], end, max(2, int(np.ceil(abs(end - arm[1]) / cfg.envelop_step)) + 1))
    hit = first_hit(1, walk)
    if hit is None:
        arm[1] = end
    else:
        arm[1] = _bisect(lambda v: clear(with_joint(1, v)), walk[hit - 1], walk[hit], cfg.envelop_tolerance)
    r = base.copy()
    r[sl] = arm
    if object_clearance(cm, np.concatenate([q_obj, r]), robot) > cfg.max_gap:
        return None
    return arm, far, near


def sample_grasp(
    cm: ContactModel, task: Task, q_obj: np.ndarray, rng: np.random.Generator, cfg: GraspConfig = GraspConfig()
) -> Grasp | None:
    """Robot joints (all arms) near contact with the object at q_obj, or None."""
    slices = robot_slices(cm)
    candidates = []
    for robot in range(len(slices)):
        found = [
            a for a in (sample_arm(cm, task, q_obj, robot, rng, cfg) for _ in range(cfg.tries_per_arm)) if a is not None
        ]
        if not found:
            return None
        candidates.append(found)
    for _ in range(cfg.pair_tries):
        g = [np.empty(cm.n_robot) for _ in range(3)]
        for sl, found in zip(slices, candidates):
            pick = found[rng.integers(len(found))]
            for x, part in zip(g, pick):
                x[sl] = part
        if min_clearance(cm, np.concatenate([q_obj, g[0]])) > cfg.min_gap:
            return Grasp(*g)
    return None
