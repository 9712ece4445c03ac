"""Derived dataset versions: a new immutable version made from published ones by a stated rule
(schemas/derive.py): filter demos and chunks on what the data says of them, keep the most (or
least) consistent fraction, merge several versions of one task, and state training weights.

The derived version's arrays are copied from its sources, so it stays valid whatever happens to
them (gc included), and it verifies like any version. Its data identity is a function of its
sources' data identities and the rule's selection: deriving again from the same sources gives the
same identity and the same array bytes (in this home the same version: a derivation publishes
once, under the job id `derive-<hash>` of its sources' manifests and rule). The manifest's
`lineage` records the sources with their manifest hashes, the rule and what it dropped, and each
demo record its source and source demo.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from factory.data.entropy import Grid, demo_surprisal
from factory.data.format import StoreError, group_arrays
from factory.data.store import open_store
from factory.tasks import Task, get_task
from schemas.derive import DeriveRule, compare
from schemas.manifest import DemoRecord, Lineage, Manifest, ManifestBody, SourceVersion, identity_sha256, load_manifest
from workers.assemble import Layout, layout_figures, write_version
from workers.errors import WorkerError
from workers.manifest import provenance

DERIVE_FORMAT = 1  # of the selection procedure: part of every derived version's data identity
DATA = ("object_pose", "robot_q", "action")
PLAN = ("object_pose", "robot_q", "action")


class DeriveRefused(WorkerError, StoreError):
    """The rule cannot make a version: sources that do not go together, or nothing selected
    (`field`: the part of the rule at fault, for the API's 422)."""

    def __init__(self, message: str, field: str = "sources"):
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class Source:
    """A published version read whole (the arrays of a 100-demo version are a few MB)."""

    version: str
    manifest: Manifest
    manifest_sha256: str
    arrays: dict[str, np.ndarray]

    @property
    def starts_ends(self) -> tuple[np.ndarray, np.ndarray]:
        ends = self.arrays["meta/episode_ends"].astype(np.int64)
        return np.concatenate([[0], ends[:-1]]).astype(np.int64), ends


@dataclass(frozen=True)
class Candidate:
    """One source demo: where it came from, its measures and the chunks the chunk filters keep."""

    source: int
    demo: int
    record: DemoRecord
    measures: dict
    chunks: tuple[int, ...]  # episode indices of its source, in order


@dataclass(frozen=True)
class DeriveResult:
    version: str
    manifest: Manifest
    candidates: int
    already_published: bool = False  # the same derivation was published before: its version


def _read(store, version: str) -> Source:
    man = load_manifest(store, version)
    problems = store.verify(version)
    if problems:
        raise DeriveRefused(f"{version} fails verification ({len(problems)} problems, first: {problems[0]})")
    arrays = {k: np.asarray(v[:]) for k, v in group_arrays(store.open(version)).items()}
    return Source(version, man, store.manifest_sha256(version), arrays)


def _check_together(sources: list[Source]) -> None:
    """One line naming the first difference that keeps two versions out of one version."""
    first = sources[0]
    for s in sources[1:]:
        a, b = first.manifest, s.manifest
        for what, x, y in (
            ("task", a.task, b.task),
            ("pose layout", a.state, b.state),
            ("planner", a.planner, b.planner),
            ("execution", a.execution, b.execution),
            ("step", a.dt, b.dt),
        ):
            if x != y:
                hint = (
                    " (train on both with `trainer --dataset A --dataset B --mix`)"
                    if what in ("planner", "execution")
                    else ""
                )
                raise DeriveRefused(
                    f"{s.version} has {what} {y}, {first.version} {x}: a derived version holds one {what}{hint}"
                )
        if a.config != b.config:
            raise DeriveRefused(
                f"{s.version} was made with other planner, rollout or simulator settings than {first.version}: "
                "a derived version holds data of one kind"
            )


def _union_layout(sources: list[Source]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every source's poses and episode index, concatenated (demos numbered across sources)."""
    poses, ends, owner, cend = [], [], [], []
    steps, demos = 0, 0
    for s in sources:
        a = s.arrays
        poses.append(a["data/object_pose"])
        ends.append(a["meta/episode_ends"] + steps)
        cend.append(a["meta/episode_contact_end"] + steps)
        owner.append(a["meta/episode_demo"] + demos)
        steps += len(a["data/object_pose"])
        demos += s.manifest.num_demos
    return np.concatenate(poses), np.concatenate(ends), np.concatenate(owner), np.concatenate(cend)


def chunk_progress(task: Task, pose: np.ndarray, start: int, end: int, contact_end: int) -> float | None:
    """D(start) - D(end) of a chunk's contact segment (None: the chunk made no contact)."""
    if contact_end <= start:
        return None
    b = min(contact_end, end - 1)
    return float(task.progress_distance(pose[start]) - task.progress_distance(pose[b]))


def candidates(task: Task, rule: DeriveRule, sources: list[Source]) -> list[Candidate]:
    """Every source demo with its measures, its chunks filtered by the rule's chunk filters."""
    pose, ends, owner, cend = _union_layout(sources)
    grid = Grid.covering(task.pose_lb, task.pose_ub, task.entropy_cell_size)
    surprisal = demo_surprisal(pose, ends, owner, cend, grid, task.action_horizon, task.planar)
    out = []
    k = 0
    for i, s in enumerate(sources):
        starts, e_ends = s.starts_ends
        own = s.arrays["meta/episode_demo"]
        ce = s.arrays["meta/episode_contact_end"]
        p = s.arrays["data/object_pose"].astype(np.float64)
        for d, rec in enumerate(s.manifest.demos):
            eps = np.flatnonzero(own == d)
            progress = {int(e): chunk_progress(task, p, starts[e], e_ends[e], ce[e]) for e in eps}
            kept = []
            for e in eps:
                prog = progress[int(e)]
                values = {"progress": prog, "steps": float(e_ends[e] - starts[e])}
                if prog is None or all(compare(values[f.measure], f.op, f.value) for f in rule.where_chunk):
                    kept.append(int(e))
            contact = [v for v in progress.values() if v is not None]
            measures = {
                "accepted": True,
                "plan_success": rec.plan_success,
                "success": rec.success,
                "segments": float(rec.num_segments),
                "regrasps": float(rec.num_regrasps),
                "negative_segments": float(sum(v < 0 for v in contact)),
                "min_progress": float(min(contact, default=0.0)),
                "steps": float(rec.num_steps),
                "chunks": float(len(eps)),
                "position_error": rec.position_error,
                "orientation_error": rec.orientation_error,
                "attempt": float(rec.attempt),
                "entropy": float(surprisal[k]),
                "planner": s.manifest.planner,
            }
            out.append(Candidate(i, d, rec, measures, tuple(kept)))
            k += 1
    return out


def select(rule: DeriveRule, cands: list[Candidate]) -> tuple[list[Candidate], Counter]:
    """The demos the rule keeps, in source then demo order, and what dropped the others (the
    first condition each failed)."""
    dropped: Counter = Counter()
    left = []
    for c in cands:
        if rule.where_chunk and not c.chunks:
            dropped["every chunk failed the chunk filters"] += 1
            continue
        failed = next((f for f in rule.where if not f.passes(c.measures[f.measure])), None)
        if failed is not None:
            dropped[failed.text()] += 1
            continue
        left.append(c)
    keep = rule.keep
    if keep is not None and left:
        n = keep.count(len(left))
        sign = 1.0 if keep.lowest else -1.0
        order = sorted(range(len(left)), key=lambda j: (sign * left[j].measures[keep.measure], j))
        kept = sorted(order[:n])
        if len(left) > n:
            dropped[keep.text()] += len(left) - n
        left = [left[j] for j in kept]
    return left, dropped


def _layout(sources: list[Source], chosen: list[Candidate]) -> Layout:
    """The chosen demos' kept chunks copied into one layout, demos renumbered in order."""
    extra_names = sorted(set.intersection(*({k for k in s.arrays if k.startswith("meta/demo_")} for s in sources)))
    data: dict[str, list[np.ndarray]] = {k: [] for k in DATA}
    plan: dict[str, list[np.ndarray]] = {k: [] for k in PLAN}
    lengths, owner, contact = [], [], []
    extra: dict[str, list] = {k: [] for k in extra_names}
    for new, c in enumerate(chosen):
        s = sources[c.source]
        starts, ends = s.starts_ends
        for e in c.chunks:
            a, b = int(starts[e]), int(ends[e])
            for k in DATA:
                data[k].append(s.arrays[f"data/{k}"][a:b])
            for k in PLAN:
                plan[k].append(s.arrays[f"plan/{k}"][a:b])
            lengths.append(b - a)
            owner.append(new)
            contact.append(int(s.arrays["meta/episode_contact_end"][e]) - a)
        for k in extra_names:
            extra[k].append(s.arrays[k][c.demo])
    ends_new = np.cumsum(lengths).astype(np.int64)
    starts_new = ends_new - np.asarray(lengths, np.int64)
    cat = {k: np.concatenate(v) for k, v in data.items()}
    pcat = {k: np.concatenate(v) for k, v in plan.items()}
    return Layout(
        data=cat,
        meta={
            "episode_ends": ends_new,
            "episode_demo": np.asarray(owner, np.int64),
            "episode_contact_end": starts_new + np.asarray(contact, np.int64),
        },
        plan={**pcat, "episode_ends": ends_new.copy()},
        extra={k.removeprefix("meta/"): np.stack(v) for k, v in extra.items()},
    )


def data_identity(rule: DeriveRule, sources: list[Source]) -> dict:
    """What determines a derived version's bytes: its sources' data and the rule's selection."""
    return {
        "derive_format": DERIVE_FORMAT,
        "sources": [s.manifest.data_identity_sha256 for s in sources],
        "selection": rule.selection(),
    }


def derivation_id(rule: DeriveRule, sources: list[Source]) -> str:
    """The job id a derivation publishes under: one per sources' manifests and rule."""
    key = {"sources": [s.manifest_sha256 for s in sources], "rule": rule.model_dump(mode="json")}
    return "derive-" + hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]


def _body(
    rule: DeriveRule,
    task: Task,
    sources: list[Source],
    cands: list[Candidate],
    chosen: list[Candidate],
    dropped: Counter,
    layout: Layout,
    job_id: str,
    wall_s: float,
) -> ManifestBody:
    first = sources[0].manifest
    ent, fields = layout_figures(task, layout)
    ends, owner = layout.meta["episode_ends"], layout.meta["episode_demo"]
    prev = 0
    demos = []
    for i, c in enumerate(chosen):
        mine = np.flatnonzero(owner == i)
        end, n_eps = int(ends[mine[-1]]), len(mine)
        demos.append(
            c.record.model_copy(
                update={"num_steps": end - prev, "num_episodes": n_eps, "source": c.source, "source_demo": c.demo}
            )
        )
        prev = end
    per_source = Counter(c.source for c in chosen)
    n = len(cands)
    return ManifestBody(
        task=first.task,
        planner=first.planner,
        execution=first.execution,
        config=first.config,
        data_identity_sha256=identity_sha256(data_identity(rule, sources)),
        **provenance(),
        job=None,
        job_sha256=rule.sha256(),
        job_id=job_id,
        seed=0,
        seed_rule="derived (no draws): demo i keeps its source demo's seed, meta/demo_seed[i]; "
        "lineage names the source and demo",
        num_demos=len(chosen),
        num_demos_attempted=n,
        num_episodes=int(len(ends)),
        num_steps=int(len(layout.data["action"])),
        dt=first.dt,
        h_o=first.h_o,
        h_a=first.h_a,
        goal=first.goal,
        state=first.state,
        fields=fields,
        entropy=ent,
        rates={
            "plan_success": sum(c.record.plan_success for c in cands) / n,
            "accepted": len(chosen) / n,
            "execution_success": sum(c.record.success for c in cands) / n,
            "execution_success_published": sum(c.record.success for c in chosen) / len(chosen),
        },
        rejected=dict(dropped.most_common()),
        demos=demos,
        generation={"wall_seconds": round(wall_s, 3), "workers": 1, "demos_per_minute": None},
        lineage=Lineage(
            sources=[
                SourceVersion(
                    version=s.version,
                    manifest_sha256=s.manifest_sha256,
                    data_identity_sha256=s.manifest.data_identity_sha256,
                    num_demos=s.manifest.num_demos,
                    selected=per_source[i],
                    weight=None if rule.weights is None else rule.weights[i],
                )
                for i, s in enumerate(sources)
            ],
            rule=rule,
            rule_text=rule.text(),
            dropped=dict(dropped.most_common()),
        ),
    )


def derive(rule: DeriveRule, home=None, store=None) -> DeriveResult:
    """Publish the version `rule` derives from its sources (or return the one it published
    before); DeriveRefused for sources that do not go together or a rule that selects nothing."""
    store = store if store is not None else open_store(home)
    t0 = time.monotonic()
    sources = [_read(store, v) for v in rule.sources]
    _check_together(sources)
    task = get_task(sources[0].manifest.task)
    job_id = derivation_id(rule, sources)
    if (done := store.published_version(job_id)) is not None:
        return DeriveResult(done, load_manifest(store, done), sum(s.manifest.num_demos for s in sources), True)
    cands = candidates(task, rule, sources)
    chosen, dropped = select(rule, cands)
    if not chosen:
        why = ", ".join(f"{n} by {r}" for r, n in dropped.most_common())
        raise DeriveRefused(
            f"the rule selects none of the {len(cands)} demos of {' + '.join(rule.sources)} (dropped {why}); "
            "nothing published",
            field="where",
        )
    if rule.weights is not None:
        empty = [rule.sources[i] for i in range(len(sources)) if not any(c.source == i for c in chosen)]
        if empty:
            raise DeriveRefused(
                f"the rule keeps no demo of {', '.join(empty)}, which it weighs: nothing published", field="weights"
            )
    layout = _layout(sources, chosen)
    attempts = [c.record.attempt for c in chosen]
    staging = store.create_staging(job_id)
    try:
        manifest = write_version(
            staging,
            task,
            layout,
            attempts,
            lambda: _body(rule, task, sources, cands, chosen, dropped, layout, job_id, time.monotonic() - t0),
        )
        version = store.publish(staging, manifest)
    finally:
        staging.release(remove=True)
    return DeriveResult(version, load_manifest(store, version), len(cands))
