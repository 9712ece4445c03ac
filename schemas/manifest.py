"""The dataset manifest: the typed contract between generation, the dashboard, the trainer and
the policy server, and the dashboard's views document beside it.

`manifest.json` (and the root group's attributes) of every published version validate as
`Manifest`; `views.json` as `DatasetViews`. The job builds a `ManifestBody`; the store adds
the version, the format version, the size and the sha256 of every file when it publishes.
Readers go through `load_manifest` / `load_views`, which refuse a format this code does not
read (the store's `check_format`) and any field that does not fit.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

from factory.contact.scene import ContactParams
from factory.data.format import READABLE_FORMATS, VERSION_PATTERN, VIEWS, BadDocument, DatasetStore, StoreError
from factory.data.provenance import fingerprint
from factory.planning.registry import PLANNERS
from factory.sim.rollout import RolloutConfig
from factory.tasks import Task
from schemas.derive import DeriveRule
from schemas.job import ExecutionMode, JobSpec, PlannerName, TaskName


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class FieldStats(_Frozen):
    """Shape, dtype and, for 2-D arrays, per-dimension min, max, mean and std (the normalisation)."""

    shape: list[int]
    dtype: str
    min: list[float] | None = None
    max: list[float] | None = None
    mean: list[float] | None = None
    std: list[float] | None = None


class GridEntropy(_Frozen):
    origin: list[float]
    cell_size: float
    grid: list[list[float | None]]  # [x cell][y cell], None where no sample fell
    mean: float | None
    cells_with_data: int


class ProgressEntropy(_Frozen):
    values: list[float]  # progress of every contact segment, D(start) - D(end)
    bin_edges: list[float]
    counts: list[int]
    entropy: float | None
    negative_fraction: float | None


class RegraspEntropy(_Frozen):
    p: list[float]
    entropy: list[float]
    mean: float


class EntropyReport(_Frozen):
    """The paper's entropy measures of the published data (factory.data.entropy.entropy_report)."""

    h_a: int
    velocity_linear: GridEntropy
    velocity_angular: GridEntropy
    progress: ProgressEntropy
    regrasp: RegraspEntropy


class Rates(_Frozen):
    plan_success: float
    accepted: float
    execution_success: float
    execution_success_published: float


class DemoRecord(_Frozen):
    """One published demo's summary, in publication order."""

    attempt: int
    demo_seed: int
    plan_success: bool
    success: bool
    position_error: float
    orientation_error: float
    num_segments: int
    num_regrasps: int
    num_steps: int
    num_episodes: int
    plan_seconds: float
    rollout_seconds: float
    goal: list[float] | None = None  # the demo's goal pose (tasks that draw one per demo differ here)
    start: list[float] | None = None  # the start state a job was given for it (JobSpec.starts); None: drawn
    # The whole plan run once in MuJoCo without resets (JobSpec.no_reset "record" or "require");
    # None: not run. The demo's arrays are the chunked execution's either way.
    no_reset_success: bool | None = None
    no_reset_position_error: float | None = None
    no_reset_orientation_error: float | None = None
    no_reset_plans: int | None = None  # plans that run was made of (the roadmap plans again at each primitive)
    # A derived version's demo: the index of its source in `lineage.sources` and its index there.
    source: int | None = None
    source_demo: int | None = None


class Generation(_Frozen):
    wall_seconds: float  # of the run that published (a resumed job: since its resume)
    workers: int
    # Attempts made in that run per minute of it: shards an earlier run of the job finished
    # (`resumed_attempts` of them) count for neither the attempts nor the time.
    demos_per_minute: float | None
    resumed_attempts: int = 0
    # Attempts finished (in shards that ran past the version's last demo) that the version does
    # not count: made, then left out.
    discarded_attempts: int = 0


class CodeVersion(_Frozen):
    git_commit: str | None
    dirty: bool | None


class SourceVersion(_Frozen):
    """A version a derived version was made from, as it was when derived."""

    version: str = Field(pattern=VERSION_PATTERN)
    manifest_sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    data_identity_sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    num_demos: int  # the source's demos (the candidates it offered)
    selected: int  # of them, kept by the rule
    weight: float | None = None  # the rule's training weight of this source


class Lineage(_Frozen):
    """Where a derived version's demos came from: its sources, the rule, and (per demo, in
    `ManifestBody.demos`) the source and source demo of each. Its data were copied, so the
    version stays valid whatever happens to its sources."""

    sources: list[SourceVersion]
    rule: DeriveRule
    rule_text: str
    # Demos dropped, by the first condition they failed ("negative_segments == 0": 12, ...).
    dropped: dict[str, int]


class DemoSettings(_Frozen):
    """Every setting besides the seed that shapes a demo (factory.sim.demo.demo_config)."""

    planner: dict[str, Any]  # the planner's settings dataclass (checked against the registry's type)
    rollout: RolloutConfig
    contact_model: ContactParams
    mujoco: dict[str, Any]  # MuJoCo options, table and object parameters


class ManifestBody(_Frozen):
    """What the job knows about the data it publishes."""

    task: TaskName
    planner: PlannerName
    execution: ExecutionMode
    config: DemoSettings
    data_identity_sha256: str = Field(
        pattern=r"^[0-9a-f]{64}$", description="sha256 of the job's data identity (spec fields and settings)"
    )
    created_at: str
    code_version: CodeVersion
    packages: dict[str, str]
    python: str
    platform: str
    job: JobSpec | None  # None: a derived version (see `lineage`)
    job_sha256: str
    job_id: str
    seed: int
    seed_rule: str
    num_demos: int
    num_demos_attempted: int
    num_episodes: int
    num_steps: int
    dt: float
    h_o: int
    h_a: int
    goal: list[float]
    state: str
    fields: dict[str, FieldStats]
    entropy: EntropyReport
    rates: Rates
    rejected: dict[str, int]
    demos: list[DemoRecord]
    generation: Generation
    lineage: Lineage | None = None  # a derived version's sources and rule (workers/derive.py)

    @model_validator(mode="after")
    def _settings_fit_the_planner(self):
        entry = PLANNERS.get(self.planner)
        TypeAdapter(entry.config_type).validate_python(self.config.planner)
        if self.config.rollout.execution != self.execution:
            raise ValueError(
                f"execution {self.execution!r} differs from the rollout settings' {self.config.rollout.execution!r}"
            )
        return self

    def planner_config(self) -> Any:
        """The planner's settings as its registered dataclass."""
        return TypeAdapter(PLANNERS.get(self.planner).config_type).validate_python(self.config.planner)


class Manifest(ManifestBody):
    """A published version's manifest."""

    format_version: int
    version: str = Field(pattern=VERSION_PATTERN)
    size_bytes: int
    files: dict[str, str]  # path in the version -> sha256

    @model_validator(mode="after")
    def _readable(self):
        if self.format_version not in READABLE_FORMATS:
            raise ValueError(
                f"format_version {self.format_version} is not readable here "
                f"(readable: {', '.join(map(str, READABLE_FORMATS))})"
            )
        return self


class DemoCurve(_Frozen):
    """A demo's normalised distance to goal against completion, with its regrasps."""

    demo: int
    attempt: int
    completion: list[float]
    distance: list[float]  # D / D(start)
    regrasps: list[float]  # completion at each regrasp


class ExamplePath(_Frozen):
    """A demo's executed and planned object paths (downsampled), for a top view."""

    demo: int
    executed: list[list[float]]
    planned: list[list[float]]
    segment_starts: list[float]


class DatasetViews(_Frozen):
    """What the dashboard draws without reading chunk data (views.json, hashed like every file)."""

    curves: list[DemoCurve]
    examples: list[ExamplePath]


def settings_of(task, planner: str, execution: str) -> DemoSettings:
    """The settings a job with this task, planner and execution mode uses (the registry defaults)."""
    from factory.sim.demo import demo_config

    return DemoSettings.model_validate(demo_config(task, planner, rollout_cfg=RolloutConfig(execution=execution)))


def data_identity(spec: JobSpec, settings: DemoSettings, task: Task) -> dict:
    """What determines the published bytes besides the code itself: the spec's data fields, every
    planner, rollout and simulator setting, and a fingerprint of the task (scene geometry, joint
    limits and gains, goal, bounds, start and grasp samplers). The code version is recorded in
    the manifest beside it, not in it."""
    return {**spec.data_identity(), "settings": settings.model_dump(mode="json"), "task_sha256": fingerprint(task)}


def identity_sha256(identity: dict) -> str:
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()


def _invalid(version: str, name: str, e: ValidationError) -> BadDocument:
    err = e.errors()[0]
    where = ".".join(str(x) for x in err["loc"]) or "document"
    return BadDocument(
        f"dataset {version}: {name} does not fit its schema ({e.error_count()} problems; first: {where}: {err['msg']})"
    )


def load_manifest(store: DatasetStore, version: str) -> Manifest:
    """The typed manifest of a published version; StoreError for a bad name, an unreadable format
    or a manifest that does not fit the schema."""
    try:
        return Manifest.model_validate(store.manifest(version))
    except ValidationError as e:
        raise _invalid(version, "manifest.json", e) from None


def load_all(store: DatasetStore) -> tuple[list[Manifest], dict[str, str]]:
    """Every published version's manifest, oldest first, and the versions that cannot be read here
    (version -> why), so one old or damaged version does not hide the others."""
    readable, unreadable = [], {}
    for v in store.versions():
        try:
            readable.append(load_manifest(store, v))
        except StoreError as e:
            unreadable[v] = str(e)
    return readable, unreadable


def load_views(store: DatasetStore, version: str) -> DatasetViews:
    try:
        return DatasetViews.model_validate(store.document(version, VIEWS))
    except ValidationError as e:
        raise _invalid(version, VIEWS, e) from None


__all__ = [
    "Lineage",
    "SourceVersion",
    "Manifest",
    "ManifestBody",
    "DatasetViews",
    "DemoSettings",
    "load_manifest",
    "load_views",
    "data_identity",
    "identity_sha256",
    "settings_of",
]
