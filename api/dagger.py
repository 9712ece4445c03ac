"""Planner-in-the-loop rounds (DAgger with the planner as the expert): `factory dagger`.

Round r trains a policy on version V_r (round 0 may start from a given checkpoint), evaluates it
on the held-out start states (the same every round: `heldout_seed`), then evaluates it on
collection start states of their own (`collect_seed + r`, never the held-out ones), takes the
state each failed collection episode stalled or diverged at (factory.sim.evaluation.STALL_RULE),
runs the data's planner from exactly those states as a job (JobSpec.starts), and derives
V_{r+1} = V_r + the corrections (workers/derive.py, lineage recorded). After the last round the
final version is trained and evaluated once more. Every round's figures go to `dagger.json`
in the output folder as soon as they are known.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from factory.data.format import DatasetStore
from factory.errors import FactoryError
from factory.fsio import atomic_write_json
from factory.sim.evaluation import STALL_RULE, EvalConfig, stall_states, write_stall_states
from factory.tasks import get_task
from schemas.derive import DeriveRule
from schemas.job import JobSpec
from schemas.manifest import load_manifest


class BadDaggerConfig(FactoryError, ValueError):
    """A DAgger setting out of its range (the message names it)."""


@dataclass(frozen=True)
class DaggerConfig:
    rounds: int = 2  # correction rounds (rounds + 1 policies are trained and evaluated)
    preset: str = "cpu"
    epochs: int | None = None  # the preset's when None
    windows_per_epoch: int | None = None  # fixed: every round trains the same number of steps
    train_seed: int = 0
    collect_episodes: int = 50
    collect_seed: int = 7000
    heldout_episodes: int = 100
    heldout_seed: int = 424242
    corrections: int | None = None  # demos per round at most (None: one per stall state)
    job_seed: int = 9000
    workers: int = 2
    time_limit: float | None = None  # s per evaluation episode (None: the task's)

    def __post_init__(self):
        for name in ("rounds", "collect_episodes", "heldout_episodes", "workers"):
            if getattr(self, name) < 1:
                raise BadDaggerConfig(f"--{name.replace('_', '-')} must be at least 1")
        for name in ("epochs", "windows_per_epoch", "corrections"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise BadDaggerConfig(f"--{name.replace('_', '-')} must be at least 1")
        if self.time_limit is not None and not 0 < self.time_limit <= 3600:
            raise BadDaggerConfig(f"--time-limit must be in (0, 3600] s, got {self.time_limit}")
        if self.collect_seed <= self.heldout_seed < self.collect_seed + self.rounds:
            raise BadDaggerConfig("--collect-seed: the collection seeds of the rounds include the held-out seed")


@dataclass
class RoundReport:
    round: int
    version: str  # what this round's policy was trained on
    demos: int
    checkpoint: str
    heldout_success: float
    heldout: dict  # the held-out evaluation's metrics
    collect_failures: int | None = None
    stall_states: int | None = None
    corrections_version: str | None = None
    corrections: int | None = None
    next_version: str | None = None
    note: str | None = None
    seconds: dict = field(default_factory=dict)


def _train(store: DatasetStore, version: str, cfg: DaggerConfig, out: Path) -> Path:
    from factory.data.provenance import code_version
    from trainer.config import preset, with_task_horizons
    from trainer.pose_features import for_pose_dim
    from trainer.train import Trainer

    man = load_manifest(store, version)
    task = get_task(man.task)
    tc = preset(cfg.preset, epochs=cfg.epochs, seed=cfg.train_seed, windows_per_epoch=cfg.windows_per_epoch)
    tc = with_task_horizons(tc, for_pose_dim(len(man.goal)).name == "planar", task.obs_horizon, task.action_horizon)
    out.mkdir(parents=True, exist_ok=True)
    tr = Trainer(store, version, tc, out, {"code_version": code_version(), "dagger": str(out.parent)})
    with open(out / "train_log.jsonl", "a") as log:
        tr.run(log=log)
    return out / "latest.pt"  # the end of the budget, as `trainer eval` is documented to take it


def _evaluate(checkpoint: Path, episodes: int, seed: int, time_limit: float | None):
    from trainer.evaluate import evaluate
    from trainer.policy import load_policy

    policy = load_policy(checkpoint)
    return policy, evaluate(policy, episodes, seed, EvalConfig(time_limit=time_limit))


def run_dagger(
    store: DatasetStore,
    version: str,
    cfg: DaggerConfig,
    out: Path,
    checkpoint: Path | None = None,
    say: Callable[[str], None] = print,
) -> list[RoundReport]:
    """The rounds (module docstring); returns every round's report (also in out/dagger.json)."""
    from workers.derive import derive
    from workers.errors import JobFailed
    from workers.job import run_job

    out.mkdir(parents=True, exist_ok=True)
    man = load_manifest(store, version)
    task = get_task(man.task)
    reports: list[RoundReport] = []

    def save():
        atomic_write_json(
            out / "dagger.json",
            {
                "dataset": man.version,
                "config": asdict(cfg),
                "stall_rule": STALL_RULE,
                "rounds": [asdict(r) for r in reports],
            },
        )

    current = version
    for r in range(cfg.rounds + 1):
        t0 = time.monotonic()
        ck = checkpoint if (r == 0 and checkpoint is not None) else _train(store, current, cfg, out / f"round-{r}")
        t1 = time.monotonic()
        _, held = _evaluate(ck, cfg.heldout_episodes, cfg.heldout_seed, cfg.time_limit)
        m = held.metrics()
        t2 = time.monotonic()
        rep = RoundReport(
            round=r,
            version=current,
            demos=load_manifest(store, current).num_demos,
            checkpoint=str(ck),
            heldout_success=m["success_rate"],
            heldout=m,
            seconds={"train": round(t1 - t0, 1), "heldout_eval": round(t2 - t1, 1)},
        )
        reports.append(rep)
        say(f"round {r}: {current} ({rep.demos} demos) -> {m['success_rate']:.1%} of {m['episodes']} held-out episodes")
        save()
        if r == cfg.rounds:
            break
        _, col = _evaluate(ck, cfg.collect_episodes, cfg.collect_seed + r, cfg.time_limit)
        states, _ = stall_states(col, task)
        write_stall_states(
            out / f"round-{r}-stalls.json", col, task, {"checkpoint": str(ck), "seed": cfg.collect_seed + r}
        )
        rep.collect_failures = int(np.count_nonzero(~col.success))
        rep.stall_states = len(states)
        rep.seconds["collect_eval"] = round(time.monotonic() - t2, 1)
        if not len(states):
            rep.note = "every collection episode succeeded: no state to correct from; stopped"
            say(f"round {r}: {rep.note}")
            save()
            break
        n = min(len(states), cfg.corrections or len(states))
        spec = JobSpec(
            task=man.task,
            planner=man.planner,
            execution=man.execution,
            num_demos=n,
            seed=cfg.job_seed + r,
            workers=cfg.workers,
            starts=states.tolist(),
            name=f"dagger-round-{r}",
        )
        t3 = time.monotonic()
        try:
            job = run_job(spec, store.home)
        except JobFailed as e:
            rep.note = f"the planner's corrections failed: {e}; stopped"
            say(f"round {r}: {rep.note}")
            save()
            break
        rep.corrections_version, rep.corrections = job.version, job.manifest.num_demos
        merged = derive(DeriveRule(sources=[current, job.version], name=f"dagger-round-{r + 1}"), store=store)
        rep.next_version = merged.version
        rep.seconds["corrections"] = round(time.monotonic() - t3, 1)
        say(
            f"round {r}: {rep.collect_failures} of {cfg.collect_episodes} collection episodes failed; "
            f"{rep.corrections} corrections planned from their stall states ({job.version}); "
            f"{current} + {job.version} = {merged.version}"
        )
        save()
        current = merged.version
    return reports


def format_rounds(reports: list[RoundReport]) -> str:
    lines = [f"{'round':>5}  {'version':8} {'demos':>6}  {'held-out success':>16}  {'stalls':>6}  corrections"]
    for r in reports:
        corr = "-" if r.corrections is None else f"{r.corrections} ({r.corrections_version})"
        stalls = "-" if r.stall_states is None else str(r.stall_states)
        lines.append(f"{r.round:>5}  {r.version:8} {r.demos:>6}  {r.heldout_success:>16.1%}  {stalls:>6}  {corr}")
    return "\n".join(lines)


def dump(reports: list[RoundReport]) -> str:
    return json.dumps([asdict(r) for r in reports])
