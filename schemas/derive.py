"""The rule of a derived dataset version: which published versions it draws from, which of their
demos and chunks it keeps, and the weights a trainer samples its sources by.

A rule is data, recorded whole in the derived version's manifest (`Manifest.lineage`), so the
version's data identity is a function of its sources' identities and this rule
(workers/derive.py). The CLI (`factory datasets derive`) and the API (`POST /datasets/derive`)
both build one; the text forms (`negative_segments == 0`, `entropy:0.5`) parse into it here.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from typing import Annotated, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, model_validator

from factory.data.format import VERSION_PATTERN

Op = Literal["==", "!=", "<", "<=", ">", ">="]
# Per-demo measures, from the manifest's demo records and the demo's own arrays (workers/derive.py).
DEMO_MEASURES: dict[str, str] = {
    "accepted": "accepted by the generator (every published demo is)",
    "plan_success": "the plan reached the goal in the planning model",
    "success": "the execution reached the goal in MuJoCo",
    "segments": "contact segments of the plan",
    "regrasps": "regrasps of the plan",
    "negative_segments": "contact chunks whose progress D(start) - D(end) is negative",
    "min_progress": "the least progress of any of its contact chunks (0 without contact)",
    "steps": "executed steps",
    "chunks": "executed chunks (episodes)",
    "position_error": "final position error of the execution (m)",
    "orientation_error": "final orientation error of the execution (rad)",
    "attempt": "its attempt number in the job that made it (a job takes its first accepted attempts, "
    "so the lowest-attempt part of a version is what a smaller job of the same seed publishes)",
    "entropy": "its own entropy contribution: the mean surprisal of its velocity samples under the "
    "candidates' per-cell direction histograms (the average of linear, base 16, and angular, base 3)",
    "planner": "the planner that made it",
}
BOOL_MEASURES = frozenset({"accepted", "plan_success", "success"})
TEXT_MEASURES = frozenset({"planner"})
NUMBER_MEASURES = frozenset(DEMO_MEASURES) - BOOL_MEASURES - TEXT_MEASURES
# Per-chunk measures: a chunk filter keeps the contact chunks that pass (chunks without contact
# carry no progress and are kept); a demo left with no chunk is dropped.
CHUNK_MEASURES: dict[str, str] = {
    "progress": "D(start) - D(end) of the chunk's contact segment",
    "steps": "steps of the chunk",
}
DemoMeasure = Literal[
    "accepted",
    "plan_success",
    "success",
    "segments",
    "regrasps",
    "negative_segments",
    "min_progress",
    "steps",
    "chunks",
    "position_error",
    "orientation_error",
    "attempt",
    "entropy",
    "planner",
]
ChunkMeasure = Literal["progress", "steps"]
RankMeasure = Literal[
    "attempt",
    "chunks",
    "entropy",
    "min_progress",
    "negative_segments",
    "orientation_error",
    "position_error",
    "regrasps",
    "segments",
    "steps",
]
# One list of names: the descriptions above and the types agree.
assert set(get_args(DemoMeasure)) == set(DEMO_MEASURES) and set(get_args(ChunkMeasure)) == set(CHUNK_MEASURES)
assert set(get_args(RankMeasure)) == NUMBER_MEASURES
MAX_SOURCES = 32


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def compare(a, op: str, b) -> bool:
    return {
        "==": a == b,
        "!=": a != b,
        "<": a < b,
        "<=": a <= b,
        ">": a > b,
        ">=": a >= b,
    }[op]


class DemoFilter(_Frozen):
    """Keep the demos whose `measure` compares to `value` by `op`."""

    measure: DemoMeasure
    op: Op
    value: bool | float | str

    @model_validator(mode="after")
    def _value_fits(self):
        m, v = self.measure, self.value
        if m in BOOL_MEASURES and (not isinstance(v, bool) or self.op not in ("==", "!=")):
            raise ValueError(f"{m} is true or false: compare it with == or != to true or false")
        if m in TEXT_MEASURES and (not isinstance(v, str) or self.op not in ("==", "!=")):
            raise ValueError(f"{m} is a name: compare it with == or != to a name")
        if m in NUMBER_MEASURES and (isinstance(v, (bool, str)) or not math.isfinite(v)):
            raise ValueError(f"{m} is a number: compare it to a finite number")
        return self

    def passes(self, value) -> bool:
        return compare(value, self.op, self.value)

    def text(self) -> str:
        v = (
            str(self.value).lower()
            if isinstance(self.value, bool)
            else f"{self.value:g}"
            if isinstance(self.value, float)
            else self.value
        )
        return f"{self.measure} {self.op} {v}"


class ChunkFilter(_Frozen):
    """Keep the contact chunks whose `measure` compares to `value` by `op`."""

    measure: ChunkMeasure
    op: Op
    value: float = Field(allow_inf_nan=False)

    def text(self) -> str:
        return f"chunk {self.measure} {self.op} {self.value:g}"


class KeepRule(_Frozen):
    """After the filters: keep the `fraction` of the demos with the lowest (or highest) `measure`
    (at least one; ties broken by source, then demo order)."""

    measure: RankMeasure
    fraction: float = Field(gt=0.0, le=1.0)
    lowest: bool = True

    def count(self, n: int) -> int:
        return max(1, int(math.ceil(self.fraction * n - 1e-9))) if n else 0

    def text(self) -> str:
        return f"keep the {'lowest' if self.lowest else 'highest'} {self.fraction:g} by {self.measure}"


class DeriveRule(_Frozen):
    """A derived version: its sources (one: a filter; several: a merge), what it keeps, and the
    weights its sources are sampled by in training (None: every window equally likely)."""

    sources: list[Annotated[str, Field(pattern=VERSION_PATTERN)]] = Field(
        min_length=1, max_length=MAX_SOURCES, description="published versions, e.g. [v3, v5]"
    )
    where: list[DemoFilter] = Field(default=[], description="demo filters, all of which a kept demo passes")
    where_chunk: list[ChunkFilter] = Field(default=[], description="chunk filters, all of which a kept chunk passes")
    keep: KeepRule | None = None
    weights: list[float] | None = Field(
        default=None, description="per source: the share of training windows a trainer draws from its demos"
    )
    name: str | None = Field(default=None, max_length=64, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")

    @model_validator(mode="after")
    def _check(self):
        if len(set(self.sources)) != len(self.sources):
            raise ValueError("a source version is named twice")
        if self.weights is not None:
            if len(self.weights) != len(self.sources):
                raise ValueError(f"{len(self.weights)} weights for {len(self.sources)} sources")
            if not all(math.isfinite(w) and w > 0 for w in self.weights):
                raise ValueError("weights must be positive numbers")
        return self

    def selection(self) -> dict:
        """What the rule selects and weighs, without its sources' names or its label (what the
        data identity holds beside the sources' identities)."""
        return self.model_dump(mode="json", exclude={"sources", "name"})

    def sha256(self) -> str:
        return hashlib.sha256(json.dumps(self.model_dump(mode="json"), sort_keys=True).encode()).hexdigest()

    def text(self) -> str:
        """The rule in one line (what `datasets show` and the dashboard print)."""
        parts = [("merge " if len(self.sources) > 1 else "from ") + " + ".join(self.sources)]
        parts += [f.text() for f in self.where] + [f.text() for f in self.where_chunk]
        if self.keep is not None:
            parts.append(self.keep.text())
        if self.weights is not None:
            parts.append("weights " + ":".join(f"{w:g}" for w in self.weights))
        return "; ".join(parts)


_CONDITION = re.compile(r"^\s*([a-z_]+)\s*(==|!=|<=|>=|<|>)\s*(\S+)\s*$")


def parse_condition(text: str) -> tuple[str, str, bool | float | str]:
    """ "negative_segments == 0" -> ("negative_segments", "==", 0.0); true/false -> bools."""
    m = _CONDITION.match(text)
    if not m:
        raise ValueError(f"{text!r} is not a condition like 'negative_segments == 0' (measure, operator, value)")
    name, op, raw = m.groups()
    value: bool | float | str
    if raw.lower() in ("true", "false"):
        value = raw.lower() == "true"
    else:
        try:
            value = float(raw)
        except ValueError:
            value = raw
    return name, op, value


def parse_keep(text: str, lowest: bool = True) -> KeepRule:
    """ "entropy:0.5" -> keep the half with the lowest entropy."""
    measure, sep, fraction = text.partition(":")
    if not sep:
        raise ValueError(f"{text!r} is not MEASURE:FRACTION, e.g. entropy:0.5")
    try:
        f = float(fraction)
    except ValueError:
        raise ValueError(f"{text!r}: the fraction {fraction!r} is not a number") from None
    return KeepRule(measure=measure, fraction=f, lowest=lowest)
