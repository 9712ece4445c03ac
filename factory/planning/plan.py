"""A plan: alternating contact segments (the object moves) and transits (it is held still)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

CONTACT, TRANSIT = "contact", "transit"


@dataclass(frozen=True)
class Segment:
    """Planned configurations q[0..K] and the position command u[k] that takes q[k] to q[k+1]."""

    kind: str  # CONTACT or TRANSIT
    q: np.ndarray  # (K + 1, nq)
    u: np.ndarray  # (K, n_robot)

    @property
    def num_steps(self) -> int:
        return len(self.u)


@dataclass(frozen=True)
class Plan:
    """What a planner returns for one start state."""

    planner: str
    q0: np.ndarray
    segments: tuple[Segment, ...]
    reached_goal: bool
    iterations: int  # PlanContact calls (greedy) or tree nodes (Contact-RRT)
    # What the planner reports; "reject": why this plan is no demo (the job counts it as a rejection)
    info: dict = field(default_factory=dict)

    @property
    def final_q(self) -> np.ndarray:
        return self.segments[-1].q[-1] if self.segments else self.q0

    @property
    def num_contact_segments(self) -> int:
        return sum(s.kind == CONTACT for s in self.segments)

    @property
    def num_regrasps(self) -> int:
        """Transits that break contact, i.e. every transit after the first contact segment."""
        kinds = [s.kind for s in self.segments]
        first = kinds.index(CONTACT) if CONTACT in kinds else len(kinds)
        return sum(k == TRANSIT for k in kinds[first:])

    @property
    def num_steps(self) -> int:
        return sum(s.num_steps for s in self.segments)
