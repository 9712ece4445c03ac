"""How a planner regrasps: a grasp sampler and a transit planner, chosen by the task.

A task describes its hand as data in `Task.regrasp` (a `FingerHand`, or None for the arms);
`regrasp_of` builds the strategy the planners (Contact-RRT, Greedy Search) call, and they never
look at the task's name:
- `ArmRegrasp` (the default, IiwaBimanual): the arms' sweep sampler (`planning.grasp`) and
  transit planner (`planning.transit`), configured by the planner's own `grasp` and `transit`
  settings, as before this module existed.
- `FingerRegrasp` (AllegroHand): fingers close along sampled synergies (`planning.hand_grasp`);
  a transit opens the hand and closes it on the new grasp, on straight joint-space lines checked
  against the object. It regrasps only where the object rests without the fingers (on the palm):
  a transit lets go of the object, so a pose that the fingers hold up is no place to do it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from factory import se3
from factory.contact import ContactModel, SolverError
from factory.contact.detection import clearance
from factory.errors import BadConfig, FactoryError, require_positive
from factory.planning.grasp import Grasp, sample_grasp
from factory.planning.hand_grasp import Finger, HandGraspConfig, fingers_of, sample_hand_grasp
from factory.planning.plan_contact import supports
from factory.planning.transit import plan_transit
from factory.registry import overridden
from factory.tasks.base import FingerHand, Task


class Regrasp(Protocol):
    def sample(
        self, cm: ContactModel, task: Task, q: np.ndarray, rng: np.random.Generator, planner_cfg: Any
    ) -> Grasp | None:
        """A new grasp of the object at q's pose (None when the sampler fails)."""
        ...

    def transit(
        self,
        cm: ContactModel,
        task: Task,
        q_obj: np.ndarray,
        q_from: np.ndarray,
        grasp: Grasp,
        rng: np.random.Generator,
        planner_cfg: Any,
    ) -> list[np.ndarray] | None:
        """Collision-free robot waypoints from q_from to grasp.q with the object held still."""
        ...


@dataclass(frozen=True)
class ArmRegrasp:
    """The arms' sampler and transit planner with the planner's `grasp` and `transit` settings."""

    def sample(self, cm, task, q, rng, planner_cfg) -> Grasp | None:
        return sample_grasp(cm, task, q[: cm.pm.n_obj_q], rng, planner_cfg.grasp)

    def transit(self, cm, task, q_obj, q_from, grasp, rng, planner_cfg) -> list[np.ndarray] | None:
        return plan_transit(cm, task, q_obj, q_from, grasp, rng, planner_cfg.transit)


@dataclass(frozen=True)
class FingerTransitConfig:
    margin: float = 0.004  # m between finger spheres and the object away from a transit's ends
    approach: float = 0.25  # rad (max-norm) around each end where only non-penetration is asked
    resolution: float = 0.02  # rad between collision checks on a line

    def __post_init__(self):
        require_positive(self, "resolution")
        if self.margin < 0 or self.approach < 0:
            raise BadConfig("FingerTransitConfig.margin and approach must be non-negative")


@dataclass(frozen=True)
class FingerRegrasp:
    """Grasps of `finger_sets` (one set drawn uniformly per sample) from the open hand `open`."""

    groups: Mapping[str, tuple[str, ...]]  # finger name -> its joint names, in the URDF's order
    finger_sets: tuple[tuple[str, ...], ...]
    open: tuple[float, ...]  # the open hand's joints
    grasp: HandGraspConfig = field(default_factory=HandGraspConfig)
    set_choice: str = "draw"  # FingerHand.set_choice
    transit_cfg: FingerTransitConfig = field(default_factory=FingerTransitConfig)
    rest_points: int = 3  # a face on the palm: at least three of its contact points ...
    rest_gap: float = 0.003  # m: ... this close to it, ...
    # ... and that face within this angle of lying flat: three points of one edge also pass the
    # point count, and a cube balanced on its edge is what MuJoCo drops (docs/roadmap.md).
    rest_tilt: float = 0.15  # rad
    # m: a cube that lands across the palm's edge lies on the open fingers' knuckle spheres, which
    # stand 2 mm above the palm; the settling step leaves it this deep in them.
    rest_overlap: float = 0.0015
    # The regularised mass while the object settles (ContactParams.mass_scale): gravity moves it
    # 5 mm a step, within the contact tolerance (1 cm), so it cannot step through the palm.
    settle_mass_scale: float = 0.1
    settle_steps: int = 80  # a cube let go past its balance point topples in about 50

    def __post_init__(self):
        for s in self.finger_sets:
            missing = set(s) - set(self.groups)
            if missing or not s:
                raise BadConfig(f"FingerRegrasp: finger set {s} names unknown fingers {sorted(missing)}")

    def fingers(self, cm: ContactModel, names: tuple[str, ...]) -> list[Finger]:
        by_name = {f.name: f for f in fingers_of(cm, self.groups)}
        return [by_name[n] for n in names]

    def rests(self, cm: ContactModel, q_obj: np.ndarray) -> bool:
        """Whether the object lies on the palm, a face down (`rest_points` of its contact points
        within `rest_gap` of it, that face within `rest_tilt` of flat), clear of the open hand's
        fingers. The quasi-dynamic step cannot tell: an unsupported cube sinks only slowly in it
        (see Task.support_points)."""
        q = np.concatenate([q_obj, self.open])
        if se3.face_tilt(q_obj) > self.rest_tilt:
            return False
        if clearance(cm.pm, q)[0].min() < -self.rest_overlap:
            return False
        return supports(cm, q, self.rest_gap) >= self.rest_points

    def settle(self, cm: ContactModel, q_obj: np.ndarray) -> np.ndarray | None:
        """Where the object comes to rest once the hand opens (the end of `settle_path`)."""
        path = self.settle_path(cm, q_obj)
        return None if path is None else path[-1]

    def settle_path(self, cm: ContactModel, q_obj: np.ndarray) -> list[np.ndarray] | None:
        """The object's poses as it comes to rest once the hand opens: exact steps with the open
        hand under a heavier regularised mass (`settle_mass_scale`), so that gravity, which the
        planner's own setting lets act only slowly, brings it down onto the palm (a cube let go
        past its balance point topples onto its next face); None if it does not come to rest
        there within `settle_steps`. Just `[q_obj]` if it rests already."""
        n_o = cm.pm.n_obj_q
        if self.rests(cm, q_obj):
            return [np.asarray(q_obj, dtype=float)]
        heavy = _settling_model(cm, self.settle_mass_scale)
        open_ = np.asarray(self.open, dtype=float)
        q = np.concatenate([q_obj, open_])
        if clearance(cm.pm, q)[0].min() < 0:
            return None  # the open hand itself would be inside the object
        path = [np.asarray(q_obj, dtype=float)]
        for _ in range(self.settle_steps):
            try:
                q_next = heavy.exact_step(q, open_).q_next
            except SolverError:
                return None
            moved = np.linalg.norm(cm.pm.object_difference(q[:n_o], q_next[:n_o]))
            q = np.concatenate([q_next[:n_o], open_])  # the open fingers hold their command
            path.append(q[:n_o].copy())
            if moved < 1e-5:
                break
        return path if self.rests(cm, q[:n_o]) else None

    def sample(self, cm, task, q, rng, planner_cfg) -> Grasp | None:
        n_o = cm.pm.n_obj_q
        if self.set_choice == "draw":
            order = [int(rng.integers(len(self.finger_sets)))]
        else:
            order = [int(i) for i in rng.permutation(len(self.finger_sets))]
        q_obj = self.settle(cm, q[:n_o])
        if q_obj is None:
            return None
        x = None
        for i in order:
            x = sample_hand_grasp(
                cm, np.concatenate([q_obj, self.open]), self.fingers(cm, self.finger_sets[i]), rng, self.grasp
            )
            if x is not None:
                break
        if x is None:
            return None
        open_ = np.asarray(self.open, dtype=float)
        return Grasp(x[n_o:], open_, open_, q_obj)

    def transit(self, cm, task, q_obj, q_from, grasp, rng, planner_cfg) -> list[np.ndarray] | None:
        """Open the hand, then close it on the grasp (the sampler's own lines); or, first, move
        the distal joints open before the rest when the straight opening would drag a finger."""
        open_ = np.asarray(self.open, dtype=float)
        q_from = np.asarray(q_from, dtype=float)
        lifted = q_from.copy()
        for f in self.fingers(cm, tuple(self.groups)):
            distal = list(f.joints[-2:])
            lifted[distal] = open_[distal]
        for path in ([q_from, open_, grasp.q], [q_from, lifted, open_, grasp.q]):
            if self._free(cm, q_obj, path):
                return [p.copy() for p in _dedupe(path)]
        return None

    def clear_of(self, cm: ContactModel, q_obj: np.ndarray, path: list[np.ndarray]) -> bool:
        """Whether the hand moves along `path` (joint-space lines) without passing through the
        object at q_obj: only contact counts, no margin (letting go, or a stored motion replayed
        where the object is a few millimetres off)."""
        return replace(self, transit_cfg=replace(self.transit_cfg, margin=0.0))._free(cm, q_obj, path)

    def _free(self, cm: ContactModel, q_obj: np.ndarray, path: list[np.ndarray]) -> bool:
        cfg = self.transit_cfg
        start, goal = path[0], path[-1]

        def gap(x):
            return float(clearance(cm.pm, np.concatenate([q_obj, x]))[0].min())

        floor = min(0.0, gap(start), gap(goal)) - 1e-4
        # A cube lying on the open fingers' knuckles (after a pitch) touches the open hand itself:
        # away from the ends the hand then keeps as clear as it is when open, not the margin.
        margin = min(cfg.margin, gap(np.asarray(self.open, dtype=float)) - 1e-4)
        for a, b in zip(path[:-1], path[1:]):
            n = max(1, int(np.ceil(np.max(np.abs(b - a)) / cfg.resolution)))
            for k in range(n + 1):
                x = a + (b - a) * (k / n)
                near = min(np.max(np.abs(x - start)), np.max(np.abs(x - goal))) < cfg.approach
                if gap(x) < (floor if near else margin):
                    return False
        return True


_SETTLING: dict[tuple[int, float], tuple[ContactModel, ContactModel]] = {}


def _settling_model(cm: ContactModel, mass_scale: float) -> ContactModel:
    """`cm` with another mass_scale, built once per model (building one costs a Pinocchio model);
    the entry keeps `cm` itself, so a later model that reuses its id is not mistaken for it."""
    key = (id(cm), mass_scale)
    hit = _SETTLING.get(key)
    if hit is None or hit[0] is not cm:
        hit = _SETTLING[key] = (cm, cm.with_params(mass_scale=mass_scale))
    return hit[1]


def _dedupe(path: list[np.ndarray]) -> list[np.ndarray]:
    out = [path[0]]
    for p in path[1:]:
        if np.max(np.abs(p - out[-1])) > 1e-12:
            out.append(p)
    return out


ARMS = ArmRegrasp()


_BUILT: dict[int, tuple[FingerHand, FingerRegrasp]] = {}


def regrasp_of(task: Task) -> Regrasp:
    """The task's regrasp strategy: the arms' when it describes no hand, else the fingers' built
    from its FingerHand (once per description; the entry keeps the description itself, so a later
    one that reuses its id is not mistaken for it)."""
    hand = task.regrasp
    if hand is None:
        return ARMS
    hit = _BUILT.get(id(hand))
    if hit is None or hit[0] is not hand:
        strategy = FingerRegrasp(
            groups=hand.groups,
            finger_sets=hand.finger_sets,
            open=hand.open,
            grasp=overridden(HandGraspConfig(), hand.grasp),
            set_choice=hand.set_choice,
        )
        hit = _BUILT[id(hand)] = (hand, strategy)
    return hit[1]


def finger_regrasp(task: Task) -> FingerRegrasp:
    """The fingers' strategy of a hand task; FactoryError on a task without a hand."""
    rg = regrasp_of(task)
    if not isinstance(rg, FingerRegrasp):
        raise FactoryError(f"task {task.name} has no fingers to regrasp with (Task.regrasp is None)")
    return rg
