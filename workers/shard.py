"""One shard of a generation job: a fixed run of demo attempts, planned, executed and saved.

A shard is a pure function of (job spec, shard index): its demo seeds are spawned from the job
seed with numpy's SeedSequence, and its output appears whole or not at all (a local file is
written to a temporary name and renamed; an object in a bucket is one PUT), so a shard that Ray
re-runs after a worker died writes exactly the same bytes and a half-written shard is never read.
"""

from __future__ import annotations

import io
import json
import os
import re
import signal
from pathlib import Path

import numpy as np

from factory.data.store import folder_at
from schemas.job import DEMO_SEED_BITS, JobSpec

_MODELS: dict[str, tuple] = {}  # task name -> (task, contact model, MuJoCo world), built once per worker
WORKER_NICE = 10  # planning yields the CPU to the service's request handling on the same machine


def shard_seed(job_seed: int, shard: int) -> np.random.SeedSequence:
    """Shard k's seed: the k-th child of SeedSequence(job_seed) (what `.spawn(n)[k]` returns for any n > k)."""
    return np.random.SeedSequence(job_seed, spawn_key=(shard,))


def demo_seeds(job_seed: int, shard: int, shard_size: int) -> list[int]:
    """The integer seeds of the shard's demo attempts: DEMO_SEED_BITS wide, so that a seed read
    from JSON by any client (exact integers end at 2^53) replays its demo with `factory plan --seed`."""
    children = shard_seed(job_seed, shard).spawn(shard_size)
    return [int(c.generate_state(1, np.uint64)[0] >> np.uint64(64 - DEMO_SEED_BITS)) for c in children]


def shard_name(shard: int) -> str:
    return f"shard-{shard:06d}.npz"


def shard_path(shards_dir: Path, shard: int) -> Path:
    """Where a shard lies in a local shard folder."""
    return Path(shards_dir) / shard_name(shard)


def shard_indices(shards) -> list[int]:
    """The shards finished in a shard folder (LocalFolder or BucketFolder)."""
    return sorted(int(n[6:12]) for n in shards.names() if re.fullmatch(r"shard-[0-9]{6}\.npz", n))


def _models(task_name: str):
    if task_name not in _MODELS:
        try:
            os.nice(max(0, WORKER_NICE - os.nice(0)))
        except OSError:
            pass
        from factory.contact import ContactModel
        from factory.sim.mujoco_model import build_mujoco_world
        from factory.tasks import get_task

        task = get_task(task_name)
        _MODELS[task_name] = (task, ContactModel(task.scene), build_mujoco_world(task.scene))
    return _MODELS[task_name]


def _maybe_die(failpoint: str | None, shard: int, shards) -> None:
    """Fault injection: `kill_shard:K` SIGKILLs the worker in shard K's first run (a marker remembers)."""
    if failpoint != f"kill_shard:{shard}":
        return
    marker = f".killed-{shard}"
    if not shards.exists(marker):
        shards.put(marker, b"")
        os.kill(os.getpid(), signal.SIGKILL)


def run_shard(spec_json: str, shard: int, shards_dir: str, failpoint: str | None = None) -> dict:
    """Plan and execute the shard's attempts; write its npz into `shards_dir` (a local folder or
    an s3:// prefix: on a cluster each worker writes straight to the bucket); return the
    per-attempt summaries."""
    from factory.sim.demo import given_start, make_demo
    from factory.sim.rollout import RolloutConfig

    spec = JobSpec.model_validate_json(spec_json)
    shards = folder_at(shards_dir)
    task, cm, world = _models(spec.task)
    first = shard * spec.shard_size
    arrays: dict[str, list[np.ndarray]] = {
        k: [] for k in ("object_pose", "robot_q", "action", "plan_object_pose", "plan_robot_q")
    }
    ends: list[int] = []
    attempt_of: list[int] = []
    contact_end: list[int] = []
    summaries: list[dict] = []
    n = 0
    for j, seed in enumerate(demo_seeds(spec.seed, shard, spec.shard_size)):
        attempt = first + j
        start = spec.start_of(attempt)
        q0 = None if start is None else given_start(task, start)
        try:
            demo = make_demo(
                task,
                spec.planner,
                seed,
                cm=cm,
                world=world,
                rollout_cfg=RolloutConfig(execution=spec.execution),
                split=spec.split,
                q0=q0,
                no_reset=spec.no_reset_mode != "off",
            )
            s = demo.summary(task)
            if spec.no_reset_mode == "require" and s["accepted"] and not s["no_reset_success"]:
                s.update(
                    accepted=False,
                    reject_reason="no reset: the whole plan without resets missed the goal "
                    f"({s['no_reset_position_error']:.3f} m, {s['no_reset_orientation_error']:.2f} rad)",
                )
        except Exception as e:  # a planner failure is a rejected attempt, not a failed job
            demo, s = (
                None,
                {
                    "accepted": False,
                    "reject_reason": f"error: {type(e).__name__}: {e}",
                    "plan_success": False,
                    "success": False,
                },
            )
        s.update(attempt=attempt, demo_seed=seed)
        if q0 is not None:
            s["start"] = [float(x) for x in q0]
        summaries.append(s)
        if j == 0:
            _maybe_die(failpoint, shard, shards)
        if demo is None or not s["accepted"]:
            continue
        for ep in demo.rollout.episodes:
            arrays["object_pose"].append(ep.object_pose)
            arrays["robot_q"].append(ep.robot_q)
            arrays["action"].append(ep.action)
            arrays["plan_object_pose"].append(ep.plan_object_pose)
            arrays["plan_robot_q"].append(ep.plan_robot_q)
            contact_end.append(n + ep.contact_end)
            n += len(ep)
            ends.append(n)
            attempt_of.append(attempt)
    out = {
        k: (np.concatenate(v) if v else np.zeros((0, task.pose_size if "pose" in k else cm.n_robot))).astype(np.float32)
        for k, v in arrays.items()
    }
    out.update(
        episode_ends=np.array(ends, np.int64),
        episode_attempt=np.array(attempt_of, np.int64),
        episode_contact_end=np.array(contact_end, np.int64),
        summaries=np.array(json.dumps(summaries, sort_keys=True)),
    )
    buf = io.BytesIO()
    np.savez(buf, **out)  # type: ignore[arg-type]  # numpy's stub types **kwds as allow_pickle
    shards.put(shard_name(shard), buf.getvalue())
    return {"shard": shard, "summaries": summaries}


def load_shard(shards, shard: int) -> dict:
    """A shard's arrays and its summaries (list of dicts)."""
    with np.load(io.BytesIO(shards.get(shard_name(shard))), allow_pickle=False) as z:
        out = {k: z[k] for k in z.files}
    out["summaries"] = json.loads(str(out["summaries"]))
    return out
