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
from factory.planning.collision import min_clearance, min_clearances, object_clearance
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


def _bisect_many(free_at, a: np.ndarray, b: np.ndarray, tol: float) -> np.ndarray:
    """Last free value between each a[i] (free) and b[i] (not free): the bisections run in step,
    one batched check per round (`free_at(values, rows)` -> bool per row), each stopping at its
    own tolerance, so every one takes the midpoints a bisection of its own would."""
    a, b = a.astype(float), b.astype(float)
    while True:
        rows = np.flatnonzero(np.abs(b - a) > tol)
        if not len(rows):
            return a
        m = 0.5 * (a[rows] + b[rows])
        ok = free_at(m, rows)
        a[rows[ok]] = m[ok]
        b[rows[~ok]] = m[~ok]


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


def sample_arms(
    cm: ContactModel,
    task: Task,
    q_obj: np.ndarray,
    robot: int,
    rng: np.random.Generator,
    cfg: GraspConfig = GraspConfig(),
    tries: int = 1,
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray] | None]:
    """`tries` draws of one arm's near-contact joints (others parked), each with its far and near
    approach poses, or None where a draw finds none.

    The draws are made in step: their collision checks are batched (one call for all of them per
    block of their sweeps and walks and per bisection round), which gives the values one draw
    at a time would give, so the grasps are the same as sampling them one after another with
    the same generator (tests/test_collision.py).
    """
    assert task.grasp_sweeps is not None and task.park is not None, f"task {task.name} has no grasp sweeps"
    sl = robot_slices(cm)[robot]
    sweeps, park = task.grasp_sweeps[sl], task.park
    arms = np.array([[rng.uniform(min(r), max(r)) for r in sweeps] for _ in range(tries)]).reshape(tries, len(sweeps))
    arms[:, 0] = sweeps[0, 0]

    def clear(a: np.ndarray) -> np.ndarray:
        """Per row of arm joints a (m, n_arm): free of everything by min_gap."""
        r = np.repeat(park[None], len(a), axis=0)
        r[:, sl] = a
        q = np.hstack([np.broadcast_to(q_obj, (len(a), len(q_obj))), r])
        return min_clearances(cm, q, robot) > cfg.min_gap

    def with_joint(rows: np.ndarray, j: int, values: np.ndarray) -> np.ndarray:
        a = arms[rows].copy()
        a[:, j] = values
        return a

    def first_hits(rows: np.ndarray, j: int, values: list[np.ndarray], block: int = 6) -> list[int | None]:
        """Per row: the first k >= 1 at which joint j set to values[i][k] is not clear (values[i][0]
        is). The rows' values are checked `block` at a time, all rows in one call, a row leaving
        once it has its answer (a sweep that hits early costs no more checks)."""
        out: list[int | None] = [None] * len(values)
        pos = {i: 1 for i in range(len(values)) if len(values[i]) > 1}
        while pos:
            spans = {i: np.arange(k, min(len(values[i]), k + block)) for i, k in pos.items()}
            a = np.concatenate([with_joint(rows[[i]].repeat(len(ks)), j, values[i][ks]) for i, ks in spans.items()])
            free, at = clear(a), 0
            for i, ks in spans.items():
                bad = np.flatnonzero(~free[at : at + len(ks)])
                at += len(ks)
                if len(bad):
                    out[i] = int(ks[bad[0]])
                if len(bad) or ks[-1] + 1 >= len(values[i]):
                    del pos[i]
                else:
                    pos[i] = int(ks[-1]) + 1
        return out

    result: list = [None] * tries
    live = np.flatnonzero(clear(arms))
    if not len(live):
        return result
    far = arms.copy()
    grid = np.linspace(sweeps[0, 0], sweeps[0, 1], cfg.sweep_samples)
    hits = first_hits(live, 0, [grid] * len(live))
    keep = [i for i, h in enumerate(hits) if h is not None]  # a sweep that never meets the object: none
    live, hit = live[keep], np.array([hits[i] for i in keep], int)
    if not len(live):
        return result
    arms[live, 0] = _bisect_many(
        lambda v, rows: clear(with_joint(live[rows], 0, v)), grid[hit - 1], grid[hit], cfg.sweep_tolerance
    )
    near = arms.copy()
    # Close the second joint toward its end, walking (not jumping: a free end can lie beyond the
    # object, the elbow having passed through it) and bisecting at the first collision.
    end = sweeps[1, 1]
    walks = [
        np.linspace(arms[i, 1], end, max(2, int(np.ceil(abs(end - arms[i, 1]) / cfg.envelop_step)) + 1)) for i in live
    ]
    hits = first_hits(live, 1, walks)
    stopped = {i: h for i, h in enumerate(hits) if h is not None}
    arms[live[[i for i, h in enumerate(hits) if h is None]], 1] = end
    if stopped:
        rows = live[list(stopped)]
        lo = np.array([walks[i][h - 1] for i, h in stopped.items()])
        hi = np.array([walks[i][h] for i, h in stopped.items()])
        arms[rows, 1] = _bisect_many(lambda v, sub: clear(with_joint(rows[sub], 1, v)), lo, hi, cfg.envelop_tolerance)
    for i in live:
        r = park.copy()
        r[sl] = arms[i]
        if object_clearance(cm, np.concatenate([q_obj, r]), robot) > cfg.max_gap:
            continue  # not near enough to the object to be a grasp
        result[i] = (arms[i].copy(), far[i].copy(), near[i].copy())
    return result


def sample_grasp(
    cm: ContactModel, task: Task, q_obj: np.ndarray, rng: np.random.Generator, cfg: GraspConfig = GraspConfig()
) -> Grasp | None:
    """Robot joints (all arms) near contact with the object at q_obj, or None."""
    slices = robot_slices(cm)
    candidates = []
    for robot in range(len(slices)):
        found = [a for a in sample_arms(cm, task, q_obj, robot, rng, cfg, cfg.tries_per_arm) if a is not None]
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
