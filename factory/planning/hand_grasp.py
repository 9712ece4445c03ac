"""SampleGrasp for a multi-finger hand: each finger closes along a sampled synergy until it
touches the object.

Per finger, a closed pose is drawn (an abduction joint uniform in a band around zero, every
flexion joint a uniform fraction of its range); the finger moves on the straight
line in joint space from the open hand toward that pose, and bisection finds where its nearest
sphere first comes within `gap` of the object. A finger whose line never reaches the object, or
which would sink into it before the gap closes (it hits with the wrong side first), or which
collides with an already placed finger, is sampled again, up to `tries` times. A grasp is the
joint configuration of the whole hand with every requested finger within [min_gap, max_gap] of
the object and the others open.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from factory.contact import ContactModel
from factory.contact.detection import clearance
from factory.contact.planning_model import sphere_positions
from factory.contact.scene import sphere_names
from factory.errors import BadConfig, require_positive


@dataclass(frozen=True)
class HandGraspConfig:
    tries: int = 12  # closed poses drawn per finger
    gap: float = 0.002  # m: the bisection's target distance of the finger's nearest sphere
    min_gap: float = 0.0  # accepted distances of that sphere
    max_gap: float = 0.005
    abduction: float = 0.25  # rad: the abduction joint is drawn in [-abduction, abduction] (clipped)
    flexion: tuple[float, float] = (0.3, 1.0)  # fractions of the way to each flexion joint's upper limit
    bisection_steps: int = 18
    finger_clearance: float = 0.001  # m between spheres of different fingers
    # m: how deep a finger's other spheres may already touch the object (a cube lying on the
    # knuckles after a pitch rests on them; 0: a finger that touches it is not closed on it)
    resting_overlap: float = 0.0

    def __post_init__(self):
        require_positive(self, "tries", "gap", "max_gap", "bisection_steps")
        if not 0 <= self.min_gap <= self.gap <= self.max_gap:
            raise BadConfig("HandGraspConfig needs 0 <= min_gap <= gap <= max_gap")
        if not 0 <= self.flexion[0] <= self.flexion[1] <= 1:
            raise BadConfig(f"HandGraspConfig.flexion must be fractions lo <= hi, got {self.flexion}")


@dataclass(frozen=True)
class Finger:
    """A finger: its joints (indices into the robot block), its spheres (indices into the
    planner's sphere list) and, among them, the spheres that make a grasp's contact: those of its
    last two links and the tip (a thumb touching with its base is not a grasp)."""

    name: str
    joints: tuple[int, ...]
    spheres: tuple[int, ...]
    contact: tuple[int, ...]


def fingers_of(cm: ContactModel, groups: Mapping[str, tuple[str, ...]]) -> list[Finger]:
    """Fingers from joint-name groups: `{"index": ("joint_0.0", ...), ...}`; a sphere belongs to
    the finger whose joints move its link."""
    scene = cm.scene
    names = [n.split("/", 1)[1] for n in scene.joint_names()]
    robot = scene.robots[0]
    owner: dict[str, str] = {}
    for fname, joints in groups.items():
        for j in robot.joints:
            if j.name in joints:
                owner[j.child] = fname
    changed = True
    while changed:  # fixed joints (the tips) belong to their parent's finger
        changed = False
        for j in robot.joints:
            if j.parent in owner and j.child not in owner:
                owner[j.child] = owner[j.parent]
                changed = True
    spheres = sphere_names(scene)
    by_name = {j.name: j for j in robot.joints}
    out = []
    for fname, joints in groups.items():
        idx = tuple(names.index(j) for j in joints)
        sph = tuple(i for i, s in enumerate(spheres) if owner.get(s.split("/")[1]) == fname)
        distal = {by_name[j].child for j in joints[-2:]}
        distal |= {j.child for j in robot.joints if j.kind == "fixed" and j.parent in distal}
        contact = tuple(i for i in sph if spheres[i].split("/")[1] in distal)
        out.append(Finger(fname, idx, sph, contact))
    return out


def _finger_gaps(cm: ContactModel, q: np.ndarray, finger: Finger) -> tuple[float, float]:
    """Distance to the object of the finger's nearest contact sphere, and of its nearest sphere."""
    d = clearance(cm.pm, q)[0]
    return float(d[list(finger.contact)].min()), float(d[list(finger.spheres)].min())


def _fingers_clear(cm: ContactModel, q: np.ndarray, a: Finger, placed: list[Finger], margin: float) -> bool:
    if not placed:
        return True
    P = sphere_positions(cm.pm, q)
    r = cm.pm.spheres.radius
    mine = list(a.spheres)
    others = [i for f in placed for i in f.spheres]
    d = np.linalg.norm(P[mine][:, None] - P[others][None], axis=-1) - r[mine][:, None] - r[others][None]
    return bool(d.min() > margin)


def close_finger(
    cm: ContactModel, q: np.ndarray, finger: Finger, target: np.ndarray, cfg: HandGraspConfig
) -> np.ndarray | None:
    """`q` with the finger moved from its current joints toward `target` until its nearest sphere
    is `cfg.gap` from the object; None if it never gets that close or sinks in on the way."""
    n_o = cm.pm.n_obj_q
    j = np.asarray(finger.joints)
    start = q[n_o + j].copy()
    tip0, near0 = _finger_gaps(cm, q, finger)
    # With resting_overlap, the finger's base may touch the object (a cube lying on the knuckles)
    # and only its contact spheres need to close in.
    resting = cfg.resting_overlap > 0 and near0 >= -cfg.resting_overlap and tip0 > cfg.gap
    if resting and near0 <= cfg.gap:
        # The object lies on this finger's base: its first flexion joint stays, or closing would
        # lift the object instead of reaching round it.
        target = np.array(target, dtype=float)
        target[1] = start[1]

    def at(t: float) -> np.ndarray:
        x = q.copy()
        x[n_o + j] = start + t * (target - start)
        return x

    if (min(tip0, near0) <= cfg.gap and not resting) or _finger_gaps(cm, at(1.0), finger)[0] > cfg.gap:
        return None
    if resting:  # only the contact spheres close in; the others lie where they already touch
        lo, hi = 0.0, 1.0
        for _ in range(cfg.bisection_steps):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if _finger_gaps(cm, at(mid), finger)[0] > cfg.gap else (lo, mid)
        x = at(hi)
        tip, nearest = _finger_gaps(cm, x, finger)
        return x if cfg.min_gap <= tip <= cfg.max_gap and nearest >= -cfg.resting_overlap else None
    lo, hi = 0.0, 1.0
    for _ in range(cfg.bisection_steps):  # the first point where any of the finger's spheres closes in
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if min(_finger_gaps(cm, at(mid), finger)) > cfg.gap else (lo, mid)
    x = at(hi)
    tip, nearest = _finger_gaps(cm, x, finger)
    # A grasp only if the contact spheres are the ones that arrived (not a knuckle or the base).
    return x if cfg.min_gap <= tip <= cfg.max_gap and nearest >= cfg.min_gap else None


def sample_hand_grasp(
    cm: ContactModel,
    q: np.ndarray,
    fingers: list[Finger],
    rng: np.random.Generator,
    cfg: HandGraspConfig = HandGraspConfig(),
) -> np.ndarray | None:
    """A configuration with every finger of `fingers` touching the object (None if one fails)."""
    n_o = cm.pm.n_obj_q
    lower, upper = cm.lower, cm.upper
    x = q.copy()
    placed: list[Finger] = []
    for f in fingers:
        j = np.asarray(f.joints)
        done = None
        for _ in range(cfg.tries):
            # Flexion joints: a fraction of the way up their range. An abduction joint (its range
            # holds zero, the straight finger) is drawn near zero instead; a thumb's base joint,
            # whose range does not hold zero, is a flexion joint.
            target = lower[j] + rng.uniform(*cfg.flexion, len(j)) * (upper[j] - lower[j])
            if lower[j[0]] <= 0.0 <= upper[j[0]]:
                target[0] = np.clip(rng.uniform(-cfg.abduction, cfg.abduction), lower[j[0]], upper[j[0]])
            y = close_finger(cm, x, f, target, cfg)
            if y is not None and _fingers_clear(cm, y, f, placed, cfg.finger_clearance):
                done = y
                break
        if done is None:
            return None
        x = done
        placed.append(f)
    assert np.all(x[n_o:] >= lower - 1e-12) and np.all(x[n_o:] <= upper + 1e-12)
    return x
