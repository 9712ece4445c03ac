"""Where a demo's seconds go, per planner, and what a job pays outside its demos.

    python bench/generation_profile.py [--cases greedy:iiwa_bimanual,rrt:iiwa_bimanual,roadmap:allegro_hand_easy:main]
                            [--demos 4] [--job-seed 39391] [--jobs 4,24,100] [--job-workers 2]

**Demos.** Each case makes the first `--demos` demos of job `--job-seed` (its shard 0's demo
seeds, the settings a job runs with) in this process, twice: once plain, for the wall time, and
once with every call of the hot path's entry points timed. The timed run splits its wall time
into exclusive categories that add up to it (the innermost timed call owns each instant):

- kernels: ProxSuite (the QP object's construction, init and solve) and LAPACK (the barrier's
  Cholesky factor and solves); MuJoCo (mj_step and the other mj_ calls of the simulation);
  kinematics (Pinocchio's forward kinematics, Jacobians, integrate, difference, and MuJoCo's
  mj_kinematics where a collision check calls it, factory.contact.batch_kinematics). Their sum
  is the floor a faster Python leaves.
- QP solves (Python): factory.contact.solvers around the kernels;
- contact-model assembly: contact detection, the step problem, the exact and smoothed steps and
  their linearisation, less the kernels and QPs inside;
- kinematics and collision: sphere positions, clearances, path checks, less Pinocchio;
- grasp sampling: the samplers' own Python (their collision checks count as collision);
- execution (Python): the rollout and the MuJoCo world's methods, less mj_ calls;
- planner (Python): everything else, the search loops themselves.

It also reports inclusive phase times (grasp sampling with its checks, transit paths, contact
planning, execution) and call counts (QPs, clearance calls and the configurations per call).
The timed run is slower than the plain one (each timed call costs about a microsecond); the
split is of the timed run, its overhead spread over the categories that make the calls.

**Jobs.** For each size in `--jobs`, one job on the embedded Ray (`--job-workers` workers) into a
fresh home: Ray's start (once, the first job), then the wall time of each step of the job (the
planning while shards run, layout, views, manifest with its entropy report, publish) against
the demos' own compute (the attempts' plan + rollout seconds over the workers). What is left of
the planning step is scheduling: worker start, uneven shards, attempts past the job's count.

The machine's load average at start and end is printed: a run beside other work is no
measurement of the code. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import types
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.machine import load  # noqa: E402

KERNEL_QP = "kernel: ProxSuite + LAPACK"
KERNEL_MJ = "kernel: MuJoCo"
KERNEL_KIN = "kernel: kinematics"  # Pinocchio, and MuJoCo's mj_kinematics under a collision check
KERNELS = (KERNEL_QP, KERNEL_MJ, KERNEL_KIN)
QP = "QP solves (Python)"
ASSEMBLY = "contact-model assembly"
COLLISION = "kinematics and collision"
GRASP = "grasp sampling"
EXECUTION = "execution (Python)"
PLANNER = "planner (Python)"
CATEGORIES = (*KERNELS, QP, ASSEMBLY, COLLISION, GRASP, EXECUTION, PLANNER)

# (module, attribute [, class]) -> category; each is timed wherever it is called from.
TIMED: dict[str, list[tuple[str, ...]]] = {
    QP: [
        ("factory.contact.solvers", "solve_qp"),
        ("factory.contact.solvers", "solve_dense_qp"),
        ("factory.contact.solvers", "barrier_newton"),
        ("factory.contact.solvers", "strictly_feasible_point"),
    ],
    ASSEMBLY: [
        ("factory.contact.detection", "detect"),
        ("factory.contact.model", "problem", "ContactModel"),
        ("factory.contact.model", "_finish", "ContactModel"),
        ("factory.contact.model", "exact_step", "ContactModel"),
        ("factory.contact.model", "smoothed_step", "ContactModel"),
        ("factory.planning.plan_contact", "linearize"),
    ],
    COLLISION: [
        ("factory.contact.planning_model", "sphere_positions"),
        ("factory.contact.planning_model", "sphere_positions_many"),
        ("factory.contact.planning_model", "kinematics"),
        ("factory.contact.planning_model", "integrate", "PlanningModel"),
        ("factory.contact.planning_model", "difference", "PlanningModel"),
        ("factory.contact.detection", "clearance"),
        ("factory.planning.collision", "min_clearance"),
        ("factory.planning.collision", "min_clearances"),
        ("factory.planning.collision", "object_clearance"),
        ("factory.planning.collision", "first_failure"),
    ],
    GRASP: [
        ("factory.planning.grasp", "sample_grasp"),
        ("factory.planning.grasp", "sample_arms"),
        ("factory.planning.hand_grasp", "sample_hand_grasp"),
        ("factory.planning.hand_grasp", "close_finger"),
    ],
    EXECUTION: [
        ("factory.sim.rollout", "rollout_plan"),
        ("factory.sim.rollout", "execute_without_resets"),
        ("factory.sim.rollout", "execute_chunks_without_resets"),
        ("factory.sim.mujoco_model", "track", "MujocoWorld"),
        ("factory.sim.mujoco_model", "set_plan_state", "MujocoWorld"),
        ("factory.sim.mujoco_model", "plan_state", "MujocoWorld"),
        ("factory.sim.mujoco_model", "sphere_positions", "MujocoWorld"),
        ("factory.sim.mujoco_model", "max_penetration", "MujocoWorld"),
    ],
}
# Inclusive phases: timed at their outermost call.
PHASES: dict[str, list[tuple[str, ...]]] = {
    "grasp sampling (with its checks)": [
        ("factory.planning.grasp", "sample_grasp"),
        ("factory.planning.hand_grasp", "sample_hand_grasp"),
    ],
    "transit paths": [("factory.planning.transit", "plan_transit")],
    "contact planning": [("factory.planning.plan_contact", "plan_contact")],
    "execution": [
        ("factory.sim.rollout", "rollout_plan"),
        ("factory.sim.rollout", "execute_without_resets"),
        ("factory.sim.rollout", "execute_chunks_without_resets"),
    ],
}
COUNTED = {
    "min_clearances",
    "solve_qp",
    "solve_dense_qp",
    "barrier_newton",
    "mj_step",
    "mj_kinematics",
    "forwardKinematics",
}


class Ledger:
    """Exclusive time per category (a stack: the innermost timed call owns the clock), inclusive
    time per phase, and call counts."""

    def __init__(self) -> None:
        self.exclusive: dict[str, float] = defaultdict(float)
        self.inclusive: dict[str, float] = defaultdict(float)
        self.calls: Counter = Counter()
        self.configs = 0  # configurations checked by min_clearances
        self.stack = [PLANNER]
        self.open_phases: Counter = Counter()
        self.mark = time.perf_counter()

    def enter(self, category: str) -> None:
        now = time.perf_counter()
        self.exclusive[self.stack[-1]] += now - self.mark
        self.stack.append(category)
        self.mark = now

    def leave(self) -> None:
        now = time.perf_counter()
        self.exclusive[self.stack.pop()] += now - self.mark
        self.mark = now

    def timed(self, fn, category: str, name: str):
        ledger = self
        counted = name in COUNTED

        def call(*a, **k):
            if counted:
                ledger.calls[name] += 1
                if name == "min_clearances":
                    ledger.configs += len(a[1])
            # MuJoCo's kernel serves the simulation and, inside a collision check, the batched kinematics.
            ledger.enter(KERNEL_KIN if category == KERNEL_MJ and ledger.stack[-1] == COLLISION else category)
            try:
                return fn(*a, **k)
            finally:
                ledger.leave()

        call.__wrapped__ = fn  # type: ignore[attr-defined]
        return call

    def phased(self, fn, phase: str):
        ledger = self

        def call(*a, **k):
            outer = ledger.open_phases[phase] == 0
            ledger.open_phases[phase] += 1
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                ledger.open_phases[phase] -= 1
                if outer:
                    ledger.inclusive[phase] += time.perf_counter() - t

        call.__wrapped__ = fn  # type: ignore[attr-defined]
        return call


@dataclass
class Patches:
    """Replaced attributes, restored by `undo` (the timed run leaves the process as it found it)."""

    done: list

    def set(self, owner, name: str, value) -> None:
        self.done.append((owner, name, owner.__dict__[name] if isinstance(owner, type) else getattr(owner, name)))
        setattr(owner, name, value)

    def replace_everywhere(self, orig, value) -> None:
        """Every module-level name bound to `orig` (a `from x import f` copies the binding)."""
        for mod in list(sys.modules.values()):
            name = getattr(mod, "__name__", "") or ""
            if not name.startswith(("factory", "workers")):
                continue
            for attr, v in list(vars(mod).items()):
                if v is orig:
                    self.set(mod, attr, value)

    def undo(self) -> None:
        for owner, name, value in reversed(self.done):
            setattr(owner, name, value)
        self.done.clear()


class _TimedQP:
    """ProxSuite's dense QP with its construction, init and solve timed as the QP kernel."""

    real = None
    ledger: Ledger

    def __init__(self, *a):
        self.ledger.enter(KERNEL_QP)
        try:
            self._qp = self.real(*a)
        finally:
            self.ledger.leave()

    def init(self, *a, **k):
        self.ledger.enter(KERNEL_QP)
        try:
            return self._qp.init(*a, **k)
        finally:
            self.ledger.leave()

    def solve(self, *a, **k):
        self.ledger.enter(KERNEL_QP)
        try:
            return self._qp.solve(*a, **k)
        finally:
            self.ledger.leave()

    def __getattr__(self, name):
        return getattr(self._qp, name)


def instrument(ledger: Ledger) -> Patches:
    import importlib

    import mujoco
    import pinocchio

    import factory.contact.model as model
    import factory.contact.solvers as solvers

    p = Patches([])
    for category, entries in TIMED.items():
        for mod_name, attr, *cls in entries:
            mod = importlib.import_module(mod_name)
            if cls:
                owner = getattr(mod, cls[0])
                p.set(owner, attr, ledger.timed(owner.__dict__[attr], category, attr))
            else:
                orig = getattr(mod, attr)
                p.replace_everywhere(orig, ledger.timed(orig, category, attr))
    for phase, entries in PHASES.items():
        for mod_name, attr in entries:
            mod = importlib.import_module(mod_name)
            orig = getattr(mod, attr)
            p.replace_everywhere(orig, ledger.phased(orig, phase))
    for name in dir(mujoco):
        if name.startswith("mj_") and callable(getattr(mujoco, name)):
            p.set(mujoco, name, ledger.timed(getattr(mujoco, name), KERNEL_MJ, name))
    for name in ("forwardKinematics", "computeJointJacobians", "integrate", "difference", "updateFramePlacements"):
        p.set(pinocchio, name, ledger.timed(getattr(pinocchio, name), KERNEL_KIN, name))
    for mod in (solvers, model):
        for name in ("dpotrf", "dpotrs"):
            if hasattr(mod, name):
                p.set(mod, name, ledger.timed(getattr(mod, name), KERNEL_QP, name))
    real = solvers.proxsuite
    timed_qp = type("TimedQP", (_TimedQP,), {"real": real.proxqp.dense.QP, "ledger": ledger})
    proxqp = types.SimpleNamespace(
        dense=types.SimpleNamespace(QP=timed_qp),
        InitialGuess=real.proxqp.InitialGuess,
        QPSolverOutput=real.proxqp.QPSolverOutput,
    )
    p.set(solvers, "proxsuite", types.SimpleNamespace(proxqp=proxqp))
    return p


def _demo_args(planner: str, task_name: str, split: str | None):
    from schemas.job import JobSpec

    spec = JobSpec(task=task_name, planner=planner, split=split, num_demos=1)
    return spec


def profile_case(planner: str, task_name: str, split: str | None, job_seed: int, n: int) -> dict:
    from factory.contact import ContactModel
    from factory.sim.demo import make_demo
    from factory.sim.mujoco_model import build_mujoco_world
    from factory.sim.rollout import RolloutConfig
    from factory.tasks import get_task
    from workers.shard import demo_seeds

    spec = _demo_args(planner, task_name, split)
    task = get_task(task_name)
    cm, world = ContactModel(task.scene), build_mujoco_world(task.scene)
    seeds = demo_seeds(job_seed, 0, n)
    kw = dict(
        cm=cm,
        world=world,
        rollout_cfg=RolloutConfig(execution=spec.execution),
        split=spec.split,
        no_reset=spec.no_reset_mode != "off",
    )
    make_demo(task, planner, seeds[0], **kw)  # caches (library, model tables) filled before timing
    plain = 0.0
    accepted = 0
    for s in seeds:
        t = time.perf_counter()
        d = make_demo(task, planner, s, **kw)
        plain += time.perf_counter() - t
        accepted += bool(d.summary(task)["accepted"])
    ledger = Ledger()
    patches = instrument(ledger)
    try:
        t = time.perf_counter()
        ledger.mark = t
        for s in seeds:
            make_demo(task, planner, s, **kw)
        now = time.perf_counter()
        ledger.exclusive[ledger.stack[-1]] += now - ledger.mark
        timed = now - t
    finally:
        patches.undo()
    excl = {c: ledger.exclusive.get(c, 0.0) for c in CATEGORIES}
    kernel = sum(excl[c] for c in KERNELS)
    return {
        "planner": planner,
        "task": task_name,
        "split": split,
        "demos": n,
        "accepted": accepted,
        "no_reset": spec.no_reset_mode,
        "seconds_per_demo": round(plain / n, 3),
        "timed_seconds_per_demo": round(timed / n, 3),
        "split_seconds_per_demo": {c: round(v / n, 4) for c, v in excl.items()},
        "split_fraction": {c: round(v / timed, 4) for c, v in excl.items()},
        "kernel_fraction": round(kernel / timed, 4),
        "phases_seconds_per_demo": {k: round(v / n, 4) for k, v in ledger.inclusive.items()},
        "calls_per_demo": {k: round(v / n, 1) for k, v in sorted(ledger.calls.items())},
        "configs_per_clearance_call": round(ledger.configs / max(1, ledger.calls["min_clearances"]), 2),
    }


def profile_jobs(sizes: list[int], job_seed: int, workers: int, planner: str, task_name: str) -> list[dict]:
    import workers.job as job
    from cluster.ray_runtime import ensure_ray
    from schemas.job import JobSpec

    root = Path(tempfile.mkdtemp(prefix="cf-profile-"))
    t = time.perf_counter()
    ensure_ray(root, num_cpus=max(2, workers))
    ray_start = time.perf_counter() - t
    out: list[dict] = []
    orig, orig_select = job._stage, job.select_attempts
    for n in sizes:
        marks: list[tuple[str, float]] = []

        def stage(name, cancel, staging, _orig=orig, _marks=marks):
            if not _marks or _marks[-1][0] != name or name != "planning":
                _marks.append((name, time.perf_counter()))
            return _orig(name, cancel, staging)

        captured: dict = {}

        def select(spec, done, _orig=orig_select, _captured=captured):
            _captured["done"] = done
            return _orig(spec, done)

        job._stage, job.select_attempts = stage, select
        try:
            spec = JobSpec(task=task_name, planner=planner, num_demos=n, seed=job_seed, workers=workers)
            t0 = time.perf_counter()
            res = job.run_job(spec, root / f"n{n}")
            t1 = time.perf_counter()
        finally:
            job._stage, job.select_attempts = orig, orig_select
        first: dict[str, float] = {}
        for name, ts in marks:
            first.setdefault(name, ts)
        steps = ["assemble", "layout", "views", "manifest", "publish"]
        at = [t0] + [first[s] for s in steps] + [t1]
        names = ["planning", "assemble", "layout", "views", "manifest (entropy)", "publish"]
        durations = {nm: at[i + 1] - at[i] for i, nm in enumerate(names)}
        man = res.manifest
        # Every attempt the shards made, those past the job's count too (their compute is spent).
        attempts = [s for shard in captured["done"].values() for s in shard]
        demo_s = sum(float(s.get("plan_seconds", 0.0)) + float(s.get("rollout_seconds", 0.0)) for s in attempts)
        ideal = demo_s / workers
        wall = t1 - t0
        rec = {
            "num_demos": n,
            "published": man.num_demos,
            "attempted": man.num_demos_attempted,
            "made": len(attempts),
            "wall_s": round(wall, 2),
            "accepted_per_min": round(60 * man.num_demos / wall, 1),
            "steps_s": {k: round(v, 2) for k, v in durations.items()},
            "demo_compute_s": round(demo_s, 2),
            "demo_compute_over_workers_s": round(ideal, 2),
            "scheduling_s": round(durations["planning"] - ideal, 2),
            "fixed_s": round(wall - ideal, 2),
        }
        if not out:
            rec["ray_start_s"] = round(ray_start, 2)
        out.append(rec)
    return out


def _print_case(r: dict) -> None:
    print(
        f"\n{r['planner']} on {r['task']}{' (' + r['split'] + ')' if r['split'] else ''}: "
        f"{r['demos']} demos ({r['accepted']} accepted), {r['seconds_per_demo']:.2f} s per demo plain, "
        f"{r['timed_seconds_per_demo']:.2f} s timed"
    )
    print(f"  {'category':34s} {'s/demo':>8s} {'share':>7s}")
    for c in CATEGORIES:
        print(f"  {c:34s} {r['split_seconds_per_demo'][c]:8.3f} {100 * r['split_fraction'][c]:6.1f}%")
    print(f"  {'solver and simulator kernels':34s} {'':8s} {100 * r['kernel_fraction']:6.1f}%")
    print("  phases (inclusive): " + ", ".join(f"{k} {v:.2f} s" for k, v in r["phases_seconds_per_demo"].items()))
    print(
        "  calls per demo: "
        + ", ".join(f"{k} {v:g}" for k, v in r["calls_per_demo"].items())
        + f"; configurations per clearance call {r['configs_per_clearance_call']}"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="greedy:iiwa_bimanual,rrt:iiwa_bimanual,roadmap:allegro_hand_easy:main")
    ap.add_argument("--demos", type=int, default=4, help="demos per case")
    ap.add_argument("--job-seed", type=int, default=39391)
    ap.add_argument("--jobs", default="4,24,100", help="job sizes for the fixed cost ('' skips)")
    ap.add_argument("--job-workers", type=int, default=2)
    args = ap.parse_args()
    out: dict = {"job_seed": args.job_seed, "cases": []}
    load(out, "start")
    for case in filter(None, args.cases.split(",")):
        planner, task_name, *split = case.split(":")
        r = profile_case(planner, task_name, split[0] if split else None, args.job_seed, args.demos)
        _print_case(r)
        out["cases"].append(r)
    sizes = [int(x) for x in args.jobs.split(",") if x]
    if sizes:
        out["jobs"] = profile_jobs(sizes, args.job_seed, args.job_workers, "greedy", "iiwa_bimanual")
        print(f"\ngreedy jobs on iiwa_bimanual, {args.job_workers} workers, job seed {args.job_seed}:")
        print(
            f"  {'demos':>5s} {'wall s':>7s} {'/min':>6s} {'demos/workers s':>15s} {'sched s':>8s} "
            f"{'layout+views+manifest+publish s':>32s} {'fixed s':>8s}"
        )
        for j in out["jobs"]:
            st = j["steps_s"]
            tail = st["assemble"] + st["layout"] + st["views"] + st["manifest (entropy)"] + st["publish"]
            print(
                f"  {j['num_demos']:5d} {j['wall_s']:7.1f} {j['accepted_per_min']:6.1f} "
                f"{j['demo_compute_over_workers_s']:15.1f} {j['scheduling_s']:8.1f} {tail:32.2f} {j['fixed_s']:8.1f}"
            )
        print(
            "  steps: "
            + "; ".join(
                f"{j['num_demos']}: " + ", ".join(f"{k} {v}" for k, v in j["steps_s"].items()) for j in out["jobs"]
            )
        )
        if "ray_start_s" in out["jobs"][0]:
            print(f"  Ray start (once per process): {out['jobs'][0]['ray_start_s']} s")
    load(out, "end")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
