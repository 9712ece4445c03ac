"""Run a generation job on Ray: shards of demo attempts in parallel, then one atomic publish.

Determinism: shard k always holds attempts [k * shard_size, (k + 1) * shard_size) with seeds
spawned from the job seed, and the dataset takes the first `num_demos` accepted attempts in
attempt order. Workers only change how fast shards finish, never which demos are published,
so the data is byte-identical for any number of workers and after any retries.
"""

from __future__ import annotations

import math
import os
import platform
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime

import numpy as np

from cluster.ray_runtime import ensure_ray
from factory.data.bucket import LeaseLost, is_bucket
from factory.data.entropy import Grid, entropy_report
from factory.data.format import FAILPOINT_ENV, VIEWS, count_problems, failpoint, field_stats
from factory.data.provenance import code_version, package_versions
from factory.data.store import open_store, write_layout
from factory.data.views import dataset_views
from schemas.job import JobSpec, new_job_id
from schemas.manifest import (
    DatasetViews,
    DemoRecord,
    DemoSettings,
    Manifest,
    ManifestBody,
    data_identity,
    identity_sha256,
    load_manifest,
    settings_of,
)
from workers.errors import WorkerError
from workers.shard import load_shard, run_shard, shard_indices

# What a shard task needs to reach the job's bucket, taken from the driver where set: on a cluster
# whose nodes have their own credentials (an instance profile) none of these need to be set.
AWS_ENV = (
    "AWS_ENDPOINT_URL",
    "AWS_REGION",
    "AWS_DEFAULT_REGION",
    "AWS_ALLOW_HTTP",
    "AWS_ACCESS_KEY_ID",
    "AWS_SECRET_ACCESS_KEY",
    "AWS_SESSION_TOKEN",
)


def forwarded_env() -> dict[str, str]:
    return {k: os.environ[k] for k in AWS_ENV if os.environ.get(k)}


SEED_RULE = (
    "shard k = SeedSequence(seed).spawn(k + 1)[k]; attempt j of shard k has seed "
    "int(child_j.generate_state(1, uint64)[0] >> 11) (53 bits) for child_j = shard.spawn(shard_size)[j]; "
    "replay one with `factory plan --seed <meta/demo_seed[i]>`"
)


class JobFailed(WorkerError):
    """The job ended without publishing (cap reached, shard error); the message says why."""


class JobCancelled(WorkerError):
    """The job was cancelled or interrupted; nothing was published."""


class StaleStaging(WorkerError):
    """A job id's staging holds shards of a different spec or settings."""


class CancelRefused(WorkerError):
    """The job has passed its commit point: its version exists and a cancel cannot undo it."""

    def __init__(self, job_id: str, version: str):
        super().__init__(f"job {job_id} has already published {version}; a published version is not withdrawn")
        self.version = version


class CancelToken(threading.Event):
    """Set to stop a job; `keep_staging=True` keeps its finished shards for a later resume
    (a service shutting down), otherwise the staging is removed (a user's cancel).

    A user's cancel (`request`) and the job's commit (`commit`) exclude each other: a cancel
    that comes first stops the commit, one that comes during or after it is refused with the
    version, so "cancelled" always means nothing was published."""

    keep_staging = False

    def __init__(self) -> None:
        super().__init__()
        self._commit = threading.Lock()
        self.version: str | None = None

    def request(self) -> str | None:
        """Cancel unless the job has committed; returns the committed version if it has."""
        with self._commit:
            if self.version is not None:
                return self.version
            self.set()
            return None

    def commit(self, publish: Callable[[], str]) -> str:
        """Run the publish unless the token is set (JobCancelled); records the version."""
        with self._commit:
            if self.is_set():
                raise JobCancelled("cancelled" if not self.keep_staging else "interrupted")
            self.version = publish()
            return self.version


def _stage(name: str, cancel: CancelToken | None, staging) -> None:
    """A point between the job's steps: fault injection, then the cancel and lease checks."""
    failpoint(f"job:{name}")
    if cancel is not None and cancel.is_set():
        raise JobCancelled("cancelled" if not cancel.keep_staging else "interrupted")
    lost = getattr(staging, "lost", None)
    if lost:
        raise JobFailed(lost)


@dataclass
class Progress:
    """Live counters of a job (what the progress bar and the service show)."""

    attempted: int = 0
    accepted: int = 0
    rejected: int = 0
    shards_done: int = 0
    resumed: int = 0  # attempts finished by an earlier run of the job (reused shards)
    elapsed_s: float = 0.0
    target: int = 0
    reasons: Counter = field(default_factory=Counter)

    @property
    def demos_per_minute(self) -> float:
        """Attempts made by this run per minute of this run (reused shards count for neither)."""
        return 60.0 * (self.attempted - self.resumed) / self.elapsed_s if self.elapsed_s > 0 else 0.0

    def to_dict(self) -> dict:
        return {
            "attempted": self.attempted,
            "accepted": self.accepted,
            "rejected": self.rejected,
            "shards_done": self.shards_done,
            "elapsed_s": round(self.elapsed_s, 3),
            "demos_per_minute": round(self.demos_per_minute, 3),
            "target": self.target,
        }


@dataclass(frozen=True)
class JobResult:
    version: str
    manifest: Manifest
    progress: Progress
    already_published: bool = False  # an earlier run of the job id committed this version

    @property
    def counts(self) -> dict:
        return final_counts(self.manifest)


def final_counts(m: Manifest) -> dict:
    """A published job's counters, as its manifest states them: the attempts up to the last demo
    taken (shards that finished past it, out of order, count for none), and the run's rate."""
    return {
        "attempted": m.num_demos_attempted,
        "accepted": m.num_demos,
        "rejected": m.num_demos_attempted - m.num_demos,
        "demos_per_minute": m.generation.demos_per_minute or 0.0,
    }


def _reason_kind(reason: str) -> str:
    """Group reject reasons: 'chunk 3: the object left the pose bounds at sample 12' -> 'left the pose bounds'."""
    if reason.startswith("error:"):
        return reason.split(":")[1].strip()
    text = reason.split(":", 1)[-1].strip()
    return text.split(" at sample")[0].split(" (")[0].removeprefix("the object ")


def _schedule(spec: JobSpec, staging, progress: Progress, on_progress, cancel, t0, ray_dir) -> dict[int, list]:
    """Run shards until the first num_demos accepted attempts are known; returns shard -> summaries.

    Ray is joined only when a shard has to run (a resumed job whose shards are all finished
    assembles and publishes without it)."""
    import ray

    remote = ray.remote(num_cpus=1, max_retries=3)(run_shard)
    if is_bucket(staging.shards_url):
        remote = remote.options(runtime_env={"env_vars": forwarded_env()})
    fp = os.environ.get(FAILPOINT_ENV, "")
    failpoint = fp if fp.startswith("kill_shard:") else None
    spec_json = spec.model_dump_json()
    max_shards = math.ceil(spec.max_attempts / spec.shard_size)
    done: dict[int, list] = {}

    def record(shard, summaries):
        done[shard] = summaries
        progress.shards_done += 1
        for s in summaries:
            progress.attempted += 1
            if s["accepted"]:
                progress.accepted += 1
            else:
                progress.rejected += 1
                progress.reasons[_reason_kind(s["reject_reason"])] += 1

    # Resume: shards already written to staging by an earlier run of this job are reused.
    for k in shard_indices(staging.shards_dir):
        if k < max_shards:
            record(k, load_shard(staging.shards_dir, k)["summaries"])
    progress.resumed = progress.attempted
    if done and on_progress:
        on_progress(progress)

    def accepted(k: int) -> int:
        return sum(s["accepted"] for s in done[k])

    # `optimistic` counts the accepted attempts in shards below `next_shard`, taking every shard
    # still running as fully accepted: while it falls short of num_demos, the next shard may be
    # needed; once it does not, starting more would only make work the dataset will not use.
    inflight: dict = {}
    next_shard, optimistic = 0, 0
    prefix, prefix_accepted = 0, 0  # the contiguous run of finished shards from 0, and its count
    try:
        while True:
            while prefix in done:
                prefix_accepted += accepted(prefix)
                prefix += 1
            if prefix_accepted >= spec.num_demos:
                break
            while len(inflight) < spec.workers:
                while next_shard in done and next_shard < max_shards:  # finished before a resume
                    optimistic += accepted(next_shard)
                    next_shard += 1
                if next_shard >= max_shards or optimistic >= spec.num_demos:
                    break
                ensure_ray(ray_dir)
                inflight[remote.remote(spec_json, next_shard, staging.shards_url, failpoint)] = next_shard
                optimistic += spec.shard_size
                next_shard += 1
            if not inflight:
                break  # the cap is reached
            ready, _ = ray.wait(list(inflight), num_returns=1, timeout=0.5)
            _stage("planning", cancel, staging)
            for ref in ready:
                shard = inflight.pop(ref)
                try:
                    record(shard, ray.get(ref)["summaries"])
                except ray.exceptions.RayError as e:
                    raise JobFailed(f"shard {shard} failed: {e}") from e
                optimistic -= spec.shard_size - accepted(shard)
            progress.elapsed_s = time.monotonic() - t0
            if on_progress and ready:
                on_progress(progress)
    finally:
        for ref in inflight:
            ray.cancel(ref, force=True)
    if cancel is not None and cancel.is_set():
        raise JobCancelled("cancelled" if not cancel.keep_staging else "interrupted")
    if prefix_accepted < spec.num_demos:
        reasons = ", ".join(f"{n} {r}" for r, n in progress.reasons.most_common()) or "none"
        raise JobFailed(
            f"only {progress.accepted} of {spec.num_demos} demos accepted after "
            f"{progress.attempted} attempts, the cap for this job (num_demos x "
            f"max_attempts_factor {spec.max_attempts_factor:g}); rejected: {reasons}"
        )
    return done


def _select(spec: JobSpec, done: dict[int, list]) -> tuple[list[dict], list[dict]]:
    """The first num_demos accepted attempts (in attempt order) and every attempt up to the last one."""
    taken: list[dict] = []
    attempted: list[dict] = []
    for k in sorted(done):
        for s in done[k]:
            if len(taken) == spec.num_demos:
                return taken, attempted
            attempted.append(s)
            if s["accepted"]:
                taken.append(s)
    return taken, attempted


def _assemble(spec: JobSpec, staging, taken: list[dict]) -> tuple[dict, dict, dict, dict]:
    """Concatenate the chosen demos' episodes from the shard files into the published layout."""
    index = {s["attempt"]: i for i, s in enumerate(taken)}
    last_shard = taken[-1]["attempt"] // spec.shard_size
    parts: dict[str, list[np.ndarray]] = {
        k: [] for k in ("object_pose", "robot_q", "action", "plan_object_pose", "plan_robot_q")
    }
    lengths: list[int] = []
    demo: list[int] = []
    contact_off: list[int] = []
    for k in range(last_shard + 1):
        sh = load_shard(staging.shards_dir, k)
        ends = sh["episode_ends"]
        starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
        for e, att in enumerate(sh["episode_attempt"]):
            if int(att) not in index:
                continue
            a, b = starts[e], ends[e]
            for name in parts:
                parts[name].append(sh[name][a:b])
            lengths.append(int(b - a))
            demo.append(index[int(att)])
            contact_off.append(int(sh["episode_contact_end"][e] - a))
    ends = np.cumsum(lengths).astype(np.int64)
    starts = ends - np.array(lengths, np.int64)
    cat = {k: np.concatenate(v).astype(np.float32) for k, v in parts.items()}
    data = {"object_pose": cat["object_pose"], "robot_q": cat["robot_q"], "action": cat["action"]}
    meta = {
        "episode_ends": ends,
        "episode_demo": np.array(demo, np.int64),
        "episode_contact_end": starts + np.array(contact_off, np.int64),
    }
    plan = {
        "object_pose": cat["plan_object_pose"],
        "robot_q": cat["plan_robot_q"],
        "action": cat["action"],
        "episode_ends": ends.copy(),
    }
    extra = {
        "demo_seed": np.array([s["demo_seed"] for s in taken], np.int64),
        "demo_attempt": np.array([s["attempt"] for s in taken], np.int64),
        "demo_goal": np.array([s["goal"] for s in taken], np.float64),
    }
    return data, meta, plan, extra


@dataclass(frozen=True)
class Layout:
    """A version's arrays as the store lays them out (factory.data.store.write_layout)."""

    data: dict[str, np.ndarray]
    meta: dict[str, np.ndarray]  # the episode index
    plan: dict[str, np.ndarray]
    extra: dict[str, np.ndarray]  # per-demo arrays (meta/demo_*)

    def arrays(self) -> dict[str, np.ndarray]:
        """ "group/name" -> array (what count_problems reads)."""
        out = {f"data/{k}": v for k, v in self.data.items()}
        out.update({f"meta/{k}": v for k, v in {**self.meta, **self.extra}.items()})
        out.update({f"plan/{k}": v for k, v in self.plan.items()})
        return out


def write_version(
    staging,
    task,
    layout: Layout,
    attempts: list[int],
    body: Callable[[], ManifestBody],
    stage: Callable[[str], None] = lambda name: None,
) -> dict:
    """Write a version's arrays and views into its staging and return its manifest (JSON), once
    the manifest's counts agree with the arrays: what a job and a derivation both publish.
    `stage(name)` runs before each step (a job's cancel and lease checks)."""
    stage("layout")
    write_layout(staging.dataset, layout.data, layout.meta, layout.plan, layout.extra)
    stage("views")
    views = DatasetViews.model_validate(dataset_views(task, layout.data, layout.meta, layout.plan, attempts))
    staging.write_document(VIEWS, views.model_dump(mode="json"))
    stage("manifest")
    manifest = body().model_dump(mode="json")
    problems = count_problems(manifest, layout.arrays(), views.model_dump(mode="json"))
    if problems:  # a bug, not bad luck: never publish a version whose counts lie
        raise JobFailed(f"the assembled version is inconsistent: {'; '.join(problems)}")
    return manifest


def layout_figures(task, layout: Layout) -> tuple[dict, dict]:
    """What every manifest states of its arrays: the entropy report and each array's statistics."""
    data, meta = layout.data, layout.meta
    ent = entropy_report(
        data["object_pose"],
        meta["episode_ends"],
        meta["episode_demo"],
        meta["episode_contact_end"],
        task.progress_distance,
        Grid.covering(task.pose_lb, task.pose_ub, task.entropy_cell_size),
        task.action_horizon,
        task.planar,
    )
    fields = {f"data/{k}": field_stats(v) for k, v in data.items()}
    fields.update({f"plan/{k}": field_stats(v) for k, v in layout.plan.items()})
    fields.update({f"meta/{k}": field_stats(v) for k, v in {**meta, **layout.extra}.items()})
    return ent, fields


def provenance() -> dict:
    """When and by what code, packages and machine a version was made."""
    return {
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "code_version": code_version(),
        "packages": package_versions(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
    }


def build_manifest(
    spec: JobSpec,
    task,
    settings: DemoSettings,
    data,
    meta,
    plan,
    extra,
    taken,
    attempted,
    job_id,
    wall_s,
    progress: Progress | None = None,
) -> ManifestBody:
    """Everything a reader needs to trust and use the version, except what the store adds."""
    ent, fields = layout_figures(task, Layout(data, meta, plan, extra))
    n_att = len(attempted)
    # Attempts this run made (all it attempted, used or not) and those reused from an earlier run.
    made, resumed = (progress.attempted, progress.resumed) if progress is not None else (n_att, 0)
    reasons = Counter(_reason_kind(s["reject_reason"]) for s in attempted if not s["accepted"])
    keep = DemoRecord.model_fields
    return ManifestBody(
        task=spec.task,
        planner=spec.planner,
        execution=spec.execution,
        # The settings behind the data (with code_version: a change to them is visible here).
        config=settings,
        data_identity_sha256=identity_sha256(data_identity(spec, settings, task)),
        **provenance(),
        job=spec,
        job_sha256=spec.sha256(),
        job_id=job_id,
        seed=spec.seed,
        seed_rule=SEED_RULE,
        num_demos=len(taken),
        num_demos_attempted=n_att,
        num_episodes=int(len(meta["episode_ends"])),
        num_steps=int(len(data["action"])),
        dt=task.data_dt,
        h_o=task.obs_horizon,
        h_a=task.action_horizon,
        goal=[float(x) for x in task.goal],
        state=f"[object_pose ({task.pose_layout}), robot_q]; action = commanded robot_q at the next step",
        fields=fields,
        entropy=ent,
        rates={
            "plan_success": sum(s["plan_success"] for s in attempted) / n_att,
            "accepted": len(taken) / n_att,
            "execution_success": sum(s["success"] for s in attempted) / n_att,
            "execution_success_published": sum(s["success"] for s in taken) / len(taken),
        },
        rejected=dict(reasons.most_common()),
        demos=[{k: s.get(k) for k in keep} for s in taken],
        generation={
            "wall_seconds": round(wall_s, 3),
            "workers": spec.workers,
            "demos_per_minute": round(60 * (made - resumed) / wall_s, 3) if wall_s > 0 else None,
            "resumed_attempts": resumed,
        },
    )


def _published(store, job_id: str, identity: dict, staging=None) -> JobResult | None:
    """The version an earlier run of this job id committed (a crash or shutdown between the
    commit and the job's state update), or None. A job id publishes at most once."""
    version = store.published_version(job_id)
    if version is None:
        return None
    man = load_manifest(store, version)
    if man.data_identity_sha256 != identity_sha256(identity):
        raise StaleStaging(f"job {job_id} already published {version} with a different job spec, settings or task")
    if staging is not None:
        staging.release(remove=True)
    else:
        store.discard_staging(job_id)
    progress = Progress(
        attempted=man.num_demos_attempted,
        accepted=man.num_demos,
        rejected=man.num_demos_attempted - man.num_demos,
        resumed=man.num_demos_attempted,
        target=man.job.num_demos if man.job is not None else man.num_demos,
    )
    return JobResult(version, man, progress, already_published=True)


def run_job(
    spec: JobSpec,
    home=None,
    job_id: str | None = None,
    on_progress: Callable[[Progress], None] | None = None,
    cancel: CancelToken | None = None,
    clean: bool = True,
) -> JobResult:
    """Generate and publish one dataset version; raises JobFailed / JobCancelled, publishing nothing.

    A `job_id` whose staging holds finished shards resumes from them; one that is already
    published returns its version (`already_published`) instead of publishing again. `clean`
    first removes staging that no live process owns (the service does this itself, keeping jobs
    it resumes).
    """
    from factory.tasks import get_task

    task = get_task(spec.task)
    settings = settings_of(task, spec.planner, spec.execution)
    identity = data_identity(spec, settings, task)
    store = open_store(home)
    if clean:
        store.clean_staging(keep={job_id} if job_id else set())  # never the staging this job resumes
    job_id = job_id or new_job_id()
    if (done_before := _published(store, job_id, identity)) is not None:
        return done_before
    staging = store.create_staging(job_id)
    # Resume only shards made with the same spec, settings and task (a code change to a default
    # would otherwise mix two kinds of demos in one version). Staging that is not this job's is
    # left as it is: the job id may simply be the wrong one.
    stale = None
    found = staging.read_identity()
    if found is not None:
        if found != identity:
            stale = f"staging of job {job_id} was made with a different job spec, settings or task"
    elif shard_indices(staging.shards_dir):
        stale = f"staging of job {job_id} has shards of unknown settings (no identity.json)"
    if stale:
        staging.release(remove=False)
        raise StaleStaging(stale)
    # Between the check above and taking the staging another run may have committed the job.
    if (done_before := _published(store, job_id, identity, staging)) is not None:
        return done_before
    published = False
    try:
        staging.write_identity(identity)
        t0 = time.monotonic()
        progress = Progress(target=spec.num_demos)
        done = _schedule(spec, staging, progress, on_progress, cancel, t0, store.local)
        _stage("assemble", cancel, staging)
        taken, attempted = _select(spec, done)
        data, meta, plan, extra = _assemble(spec, staging, taken)
        manifest = write_version(
            staging,
            task,
            Layout(data, meta, plan, extra),
            [s["attempt"] for s in taken],
            lambda: build_manifest(
                spec,
                task,
                settings,
                data,
                meta,
                plan,
                extra,
                taken,
                attempted,
                job_id,
                time.monotonic() - t0,
                progress,
            ),
            lambda name: _stage(name, cancel, staging),
        )
        _stage("publish", cancel, staging)

        def publish() -> str:
            try:
                return store.publish(staging, manifest)
            except LeaseLost as e:  # another owner runs the job now: it publishes, not this one
                raise JobFailed(str(e)) from None

        version = cancel.commit(publish) if cancel is not None else publish()
        published = True
        return JobResult(version, load_manifest(store, version), progress)
    except KeyboardInterrupt as e:
        raise JobCancelled("interrupted") from e
    finally:
        # A service shutting down keeps the job's shards for its next start; a user's cancel,
        # a failure and a publish remove them.
        keep = not published and cancel is not None and cancel.is_set() and cancel.keep_staging
        staging.release(remove=not keep)
