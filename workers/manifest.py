"""What a job's version says of itself: the manifest body (counts, rates, settings, data identity,
entropy, provenance) and the counters a published job reports."""

from __future__ import annotations

import platform
import sys
from collections import Counter
from datetime import UTC, datetime

from factory.data.provenance import code_version, package_versions
from schemas.job import JobSpec
from schemas.manifest import DemoRecord, DemoSettings, Manifest, ManifestBody, data_identity, identity_sha256
from workers.assemble import Layout, layout_figures
from workers.schedule import Progress, reason_kind

SEED_RULE = (
    "shard k = SeedSequence(seed).spawn(k + 1)[k]; attempt j of shard k has seed "
    "int(child_j.generate_state(1, uint64)[0] >> 11) (53 bits) for child_j = shard.spawn(shard_size)[j]; "
    "replay one with `factory plan --seed <meta/demo_seed[i]>`"
)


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
    layout: Layout,
    taken,
    attempted,
    job_id,
    wall_s,
    progress: Progress | None = None,
) -> ManifestBody:
    """Everything a reader needs to trust and use the version, except what the store adds."""
    ent, fields = layout_figures(task, layout)
    data, meta = layout.data, layout.meta
    n_att = len(attempted)
    # Attempts this run made (all it attempted, used or not) and those reused from an earlier run.
    made, resumed = (progress.made, progress.resumed) if progress is not None else (n_att, 0)
    reasons = Counter(reason_kind(s["reject_reason"]) for s in attempted if not s["accepted"])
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
            "discarded_attempts": made - n_att,
        },
    )


def final_counts(m: Manifest) -> dict:
    """A published job's counters, as its manifest states them: the attempts up to the last demo
    taken (shards that finished past it, out of order, count for none), and the run's rate."""
    return {
        "attempted": m.num_demos_attempted,
        "accepted": m.num_demos,
        "rejected": m.num_demos_attempted - m.num_demos,
        "discarded": m.generation.discarded_attempts,
        "demos_per_minute": m.generation.demos_per_minute or 0.0,
    }
