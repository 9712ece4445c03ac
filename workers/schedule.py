"""Which shards a job runs and when: shards of demo attempts on Ray, as many at once as the job's
workers, started only while the dataset may still need them, resumed from the shards an earlier
run left in staging; the live counters; the attempts a version takes."""

from __future__ import annotations

import math
import os
import time
from collections import Counter
from dataclasses import dataclass, field

from cluster.ray_runtime import ensure_ray
from factory.data.bucket import is_bucket
from factory.data.format import FAILPOINT_ENV
from schemas.job import JobSpec
from workers.errors import JobCancelled, JobFailed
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


@dataclass
class Progress:
    """Live counters of a job (what the progress bar and the service show), counted as the
    version will count them (`select_attempts` over the shards finished so far): attempts in
    attempt order up to the last demo it takes, never more accepted than the target; a finished
    shard's attempts past that are `discarded` (made, but no part of the version)."""

    attempted: int = 0
    accepted: int = 0
    rejected: int = 0
    discarded: int = 0
    made: int = 0  # every attempt of the finished shards (this run's and reused ones)
    shards_done: int = 0
    resumed: int = 0  # attempts finished by an earlier run of the job (reused shards)
    elapsed_s: float = 0.0
    target: int = 0
    reasons: Counter = field(default_factory=Counter)

    @property
    def demos_per_minute(self) -> float:
        """Attempts made by this run per minute of this run (reused shards count for neither)."""
        return 60.0 * (self.made - self.resumed) / self.elapsed_s if self.elapsed_s > 0 else 0.0

    def tally(self, done: dict[int, list]) -> None:
        """Count the finished shards `done` (shard -> summaries) as the version would take them."""
        taken, attempted = select(done, self.target)
        self.attempted, self.accepted = len(attempted), len(taken)
        self.rejected = self.attempted - self.accepted
        self.made = sum(len(v) for v in done.values())
        self.discarded = self.made - self.attempted
        self.shards_done = len(done)
        self.reasons = Counter(reason_kind(s["reject_reason"]) for s in attempted if not s["accepted"])

    def to_dict(self) -> dict:
        return {
            "attempted": self.attempted,
            "accepted": self.accepted,
            "rejected": self.rejected,
            "discarded": self.discarded,
            "shards_done": self.shards_done,
            "elapsed_s": round(self.elapsed_s, 3),
            "demos_per_minute": round(self.demos_per_minute, 3),
            "target": self.target,
        }


def reason_kind(reason: str) -> str:
    """Group reject reasons: 'chunk 3: the object left the pose bounds at sample 12' -> 'left the pose bounds'."""
    if reason.startswith("error:"):
        return reason.split(":")[1].strip()
    text = reason.split(":", 1)[-1].strip()
    return text.split(" at sample")[0].split(" (")[0].removeprefix("the object ")


def schedule_shards(
    spec: JobSpec, staging, progress: Progress, on_progress, cancel, stage, t0, ray_dir
) -> dict[int, list]:
    """Run shards until the first num_demos accepted attempts are known; returns shard -> summaries.

    Ray is joined only when a shard has to run (a resumed job whose shards are all finished
    assembles and publishes without it). `stage(name)` runs between waits (the job's cancel and
    lease checks); `cancel` is the job's CancelToken or None."""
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
        progress.tally(done)

    # Resume: shards already written to staging by an earlier run of this job are reused.
    for k in shard_indices(staging.shards_dir):
        if k < max_shards:
            record(k, load_shard(staging.shards_dir, k)["summaries"])
    progress.resumed = progress.made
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
            stage("planning")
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
            f"{progress.made} attempts, the cap for this job (num_demos x "
            f"max_attempts_factor {spec.max_attempts_factor:g}); rejected: {reasons}"
        )
    return done


def select(done: dict[int, list], num_demos: int) -> tuple[list[dict], list[dict]]:
    """The first num_demos accepted attempts (in attempt order) and every attempt up to the last one."""
    taken: list[dict] = []
    attempted: list[dict] = []
    for k in sorted(done):
        for s in done[k]:
            if len(taken) == num_demos:
                return taken, attempted
            attempted.append(s)
            if s["accepted"]:
                taken.append(s)
    return taken, attempted


def select_attempts(spec: JobSpec, done: dict[int, list]) -> tuple[list[dict], list[dict]]:
    """`select` with the job's count."""
    return select(done, spec.num_demos)
