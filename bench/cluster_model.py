"""What a job's scheduling leaves of W workers: the shard schedule of workers/schedule.py replayed
over measured attempt times, for worker counts this machine does not have.

    python bench/cluster_model.py --home HOME --version v1 [--workers 1,2,8,32,64] [--demos 100,1000]
                                  [--shard-size 2] [--startup 3.0] [--seed 0]

The attempt times are a published version's (each demo's plan + rollout seconds, one worker
each); a job of D demos draws its attempts from them in order (cycled, D > the version's count),
and each is rejected with the version's rejection rate (drawn with `--seed`). The replay keeps
the scheduler's rules: shards of `--shard-size` attempts started in order while the accepted
count, taking running shards as all accepted, is short of D; a job ends when the first D
accepted attempts in attempt order are finished; a worker pays `--startup` seconds once (its
process and models), measured here at about 3 s. It leaves out what the replay cannot know:
Ray's own latency (milliseconds per task) and the driver's assembly and publish (0.1-0.2 s for
24-100 demos here, bench/generation_profile.py --jobs), and every node is taken as fast as this one.

Efficiency: the attempts' compute over W x the wall time. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import heapq
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def replay(times: np.ndarray, accepted: np.ndarray, demos: int, workers: int, shard_size: int, startup: float) -> dict:
    """Wall time and efficiency of one job over attempt times and verdicts (in attempt order)."""
    n_shards = int(np.ceil(len(times) / shard_size))
    shard_time = [float(times[k * shard_size : (k + 1) * shard_size].sum()) for k in range(n_shards)]
    shard_ok = [int(accepted[k * shard_size : (k + 1) * shard_size].sum()) for k in range(n_shards)]
    free = [(startup, w) for w in range(workers)]  # (time the worker is free, worker)
    heapq.heapify(free)
    running: list[tuple[float, int]] = []  # (finish time, shard)
    finished: dict[int, float] = {}
    next_shard, optimistic, now, busy = 0, 0, 0.0, 0.0
    while True:
        # Start shards on free workers while the dataset may still need them.
        while free and next_shard < n_shards and optimistic < demos:
            t_free, w = heapq.heappop(free)
            start = max(t_free, now)
            heapq.heappush(running, (start + shard_time[next_shard], next_shard))
            busy += shard_time[next_shard]
            optimistic += shard_size
            next_shard += 1
        if not running:
            raise RuntimeError("the attempts ran out before the job's count: give more attempt times")
        now, k = heapq.heappop(running)
        finished[k] = now
        heapq.heappush(free, (now, k))  # the worker that ran shard k is free again
        optimistic -= shard_size - shard_ok[k]
        # Done when the finished prefix of shards holds the job's count.
        total, prefix = 0, 0
        while prefix in finished:
            total += shard_ok[prefix]
            prefix += 1
        if total >= demos:
            return {"wall_s": now, "compute_s": busy, "efficiency": busy / (workers * now) if now else 0.0}


def main() -> int:
    from factory.data.store import open_store

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--home", required=True)
    ap.add_argument("--version", required=True)
    ap.add_argument("--workers", default="1,2,8,32,64")
    ap.add_argument("--demos", default="100,1000")
    ap.add_argument("--shard-size", type=int, default=2)
    ap.add_argument("--startup", type=float, default=3.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    man = open_store(args.home).manifest(args.version)
    base = np.array([d["plan_seconds"] + d["rollout_seconds"] for d in man["demos"]])
    p_accept = man["num_demos"] / man["num_demos_attempted"]
    rng = np.random.default_rng(args.seed)
    out = {"version": args.version, "attempt_s_mean": round(float(base.mean()), 2), "accept_rate": round(p_accept, 3)}
    rows = []
    for demos in (int(x) for x in args.demos.split(",")):
        n = int(np.ceil(3 * demos / p_accept))
        times = np.resize(base, n)
        accepted = rng.random(n) < p_accept
        one = None
        for w in (int(x) for x in args.workers.split(",")):
            r = replay(times, accepted, demos, w, args.shard_size, args.startup)
            one = one or r["wall_s"]
            r.update(demos=demos, workers=w, speedup=one / r["wall_s"])
            rows.append(r)
            print(
                f"{demos:5d} demos, {w:3d} workers: {r['wall_s']:8.1f} s, speed-up {r['speedup']:5.1f}x "
                f"({100 * r['speedup'] / w:4.0f} % of {w}x), compute over workers x wall {100 * r['efficiency']:.0f} %"
            )
    out["rows"] = [{k: round(v, 3) if isinstance(v, float) else v for k, v in r.items()} for r in rows]
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
