"""Human-readable tables of dataset summaries (the CLI's output; the dashboard reuses the rows)."""

from __future__ import annotations

from schemas.api import DatasetSummary
from schemas.manifest import Manifest


def _fmt(v, spec=".3f") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


ROWS = (  # (key, label, format)
    ("task", "task", None),
    ("planner", "planner", None),
    ("execution", "execution", None),
    ("split", "data split", None),
    ("seed", "seed", None),
    ("demos", "demos published", None),
    ("attempted", "demos attempted", None),
    ("episodes", "episodes (chunks)", None),
    ("steps", "steps", None),
    ("plan_success", "plans reaching the goal", ".1%"),
    ("accepted", "demos accepted", ".1%"),
    ("execution_success", "executions meeting the goal", ".1%"),
    ("velocity_linear_entropy", "velocity entropy, linear (mean over cells)", ".3f"),
    ("velocity_angular_entropy", "velocity entropy, angular (mean over cells)", ".3f"),
    ("contact_segments", "contact segments", None),
    ("segments_per_demo_median", "contact segments per demo (median)", ".1f"),
    ("demo_seconds_median", "demo length, s (median)", ".1f"),
    ("progress_entropy", "progress-per-segment entropy", ".3f"),
    ("progress_negative_fraction", "segments with negative progress", ".1%"),
    ("regrasp_entropy", "regrasp entropy (mean over 25 intervals)", ".3f"),
    ("created_at", "created", None),
)


def format_table(summaries: list[DatasetSummary]) -> str:
    """Rows of figures with one column per dataset (a single column for `show`)."""
    width = max(len(label) for _, label, _ in ROWS)
    lines = [f"{'':{width}}  " + "  ".join(f"{s.version:>12}" for s in summaries)]
    for key, label, spec in ROWS:
        cells = [_fmt(getattr(s, key), spec) if spec else _fmt(getattr(s, key)) for s in summaries]
        lines.append(f"{label:{width}}  " + "  ".join(f"{c:>12}" for c in cells))
    return "\n".join(lines)


def format_list(summaries: list[DatasetSummary]) -> str:
    """One line per version."""
    head = (
        f"{'version':8} {'task':14} {'planner':7} {'demos':>6} {'steps':>8} {'plan':>6} {'exec':>6} "
        f"{'H_lin':>6} {'H_ang':>6} {'H_prog':>6} {'neg':>6} {'H_regr':>6}  created"
    )
    lines = [head]
    for s in summaries:
        lines.append(
            f"{s.version:8} {s.task:14} {s.planner:7} {s.demos:>6} {s.steps:>8} "
            f"{_fmt(s.plan_success, '.0%'):>6} {_fmt(s.execution_success, '.0%'):>6} "
            f"{_fmt(s.velocity_linear_entropy):>6} {_fmt(s.velocity_angular_entropy):>6} "
            f"{_fmt(s.progress_entropy):>6} {_fmt(s.progress_negative_fraction, '.0%'):>6} "
            f"{_fmt(s.regrasp_entropy):>6}  {s.created_at}"
            + (f"  derived from {' + '.join(s.derived_from)}" if s.derived_from else "")
        )
    return "\n".join(lines)


def format_lineage(man: Manifest) -> str:
    """A derived version's sources, rule and drops, in a few lines (`datasets show`, `derive`)."""
    lin = man.lineage
    if lin is None:
        return "lineage: made by a job (no sources)"
    lines = [f"lineage: {lin.rule_text}"]
    for s in lin.sources:
        w = "" if s.weight is None else f", weight {s.weight:g}"
        lines.append(
            f"  {s.version}: {s.selected} of {s.num_demos} demos kept{w} "
            f"(manifest sha256 {s.manifest_sha256[:12]}, data {s.data_identity_sha256[:12]})"
        )
    for why, n in lin.dropped.items():
        lines.append(f"  dropped {n}: {why}")
    return "\n".join(lines)
