"""The roadmap's primitive library built and checked in MuJoCo: each primitive kind planned a few
times (factory.planning.roadmap_library.build_candidate), every candidate executed from perturbed
starts without resets, the one that ends at its planned end most often kept, and the library
written once as its content-addressed file. Also the roadmap planner's preparation: the settings
a job records, with the library's sha256 filled in (built first if it is missing)."""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from factory import se3
from factory.contact import ContactModel
from factory.fsio import atomic_write_bytes
from factory.planning.plan import Plan
from factory.planning.roadmap import RoadmapConfig
from factory.planning.roadmap_library import (
    Library,
    LibraryBuildFailed,
    LibraryConfig,
    Primitive,
    build_candidate,
    encode,
    jsonable,
    library_bytes,
    library_path,
    library_primitives,
    load_library,
    relative,
)
from factory.sim.mujoco_model import build_mujoco_world
from factory.sim.rollout import RolloutConfig, chunk_plan, execute_chunks_without_resets
from factory.tasks.base import Task


def validate(task: Task, plan: Plan, cfg: LibraryConfig, world, cm: ContactModel, starts: int, seed: int) -> float:
    """Fraction of `starts` perturbed starts (the cube +-perturbation in x, y and yaw off the
    primitive's nominal start) from which the primitive, made again there as a query makes it
    (roadmap._track: re-anchored, its grasps closed again onto the cube, each step PlanContact from
    the actual state, with RoadmapConfig's default settings, which LIBRARY_FORMAT stands for),
    both ends near its anchored end in the planning model and, executed in MuJoCo without resets
    (closed loop), ends within 1 cm and 0.2 rad of that plan's end."""
    from factory.planning.roadmap import RoadmapConfig, _track, execution_regrasp

    rcfg = RoadmapConfig(library=cfg)
    prim = Primitive("", "", relative(plan.segments, plan.q0[:7]), 0.0)
    rng = np.random.default_rng([cfg.seed, seed, 7])
    ok = 0
    for _ in range(starts):
        dp = np.zeros(7)
        dp[:2] = rng.uniform(-cfg.perturbation[0], cfg.perturbation[0], 2)
        q_obj = se3.yaw_goal(plan.q0[:7] + dp, rng.uniform(-cfg.perturbation[1], cfg.perturbation[1]))
        q0 = np.concatenate([q_obj, plan.q0[7:]])
        segments: list = []
        q_end, made = _track(cm, task, q0, prim.anchored(q_obj), rcfg, segments, [0])
        if not made or not segments:
            continue
        remade = Plan("roadmap-primitive", q0, tuple(segments), True, 0)
        out = execute_chunks_without_resets(
            replace(task, goal=q_end[:7]),
            world,
            chunk_plan(remade),
            q0,
            RolloutConfig(),
            cm,
            execution_regrasp(cm, task, rcfg),
        )
        dp_err, dr_err = se3.pose_errors(out.final_pose, q_end[:7])
        ok += int(dp_err < 0.01 and dr_err < 0.2 and out.divergences == 0)
    return ok / starts


def build_library(task: Task, cfg: LibraryConfig = LibraryConfig(), log=None, workers: int | None = None) -> Library:
    """Build every primitive (library_primitives): `cfg.candidates` seeded builds each
    (`wrist_candidates` for a wrist-side pitch), screened from `validation_starts` perturbed MuJoCo
    starts; the one that ends at its planned end from most is kept (ties: the first) and checked
    again from `confirm_starts`, the figure recorded. A wrist-side pitch that no build makes is
    left out (the query then uses the wrist-side start nearest it); any other is LibraryBuildFailed.
    The primitives are built in `workers` processes (default: up to 2, the CPUs there are); each
    has its own seeds, so the library's bytes do not depend on how many."""
    jobs = [(task, cfg, i, kind, start) for i, (kind, start) in enumerate(library_primitives(cfg))]
    n = workers or min(2, os.cpu_count() or 1)
    if n > 1:
        # spawn: a job service may call this from a threaded process, which fork does not copy safely
        with ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("spawn")) as ex:
            results = list(ex.map(_build_primitive, jobs))
    else:
        results = [_build_primitive(j) for j in jobs]
    prims = {}
    for (_, _, _, kind, start), (prim, lines) in zip(jobs, results):
        for line in lines:
            if log:
                log(line)
        if prim is None:
            if start.startswith("wrist"):
                continue
            raise LibraryBuildFailed(f"no build of the {kind} primitive from a {start} slot reached its targets")
        prims[(kind, start)] = prim
    return encode(cfg.key(task), jsonable(asdict(cfg)), prims)


def _build_primitive(job) -> tuple[Primitive | None, list[str]]:
    task, cfg, i, kind, start = job
    cm = ContactModel(task.scene)
    world = build_mujoco_world(task.scene)
    lines: list[str] = []
    best: tuple[float, int, Plan] | None = None
    for c in range(cfg.wrist_candidates if start.startswith("wrist") else cfg.candidates):
        plan = build_candidate(cm, task, kind, start, cfg, 1000 * i + c)
        if plan is None:
            lines.append(f"{kind} from {start}: candidate {c} did not reach its phase targets")
            continue
        score = validate(task, plan, cfg, world, cm, cfg.validation_starts, 1000 * i + c)
        lines.append(
            f"{kind} from {start}: candidate {c} made again and executed to its end from {score:.0%} of starts"
        )
        if best is None or score > best[0]:
            best = (score, c, plan)
        if score == 1.0:
            break
    if best is None:
        return None, lines
    _, c, plan = best
    confirmed = validate(task, plan, cfg, world, cm, cfg.confirm_starts, 1000 * i + c + 500)
    lines.append(
        f"{kind} from {start}: kept candidate {c}, made again and executed to its end from {confirmed:.0%} of {cfg.confirm_starts} starts"
    )
    return Primitive(kind, start, relative(plan.segments, plan.q0[:7]), confirmed), lines


def ensure_library(task: Task, cfg: LibraryConfig, root: Path | None = None, log=None) -> Library:
    """The library for (task, cfg), built and written atomically if it is not there yet."""
    lib = load_library(task, cfg, root=root)
    if lib is not None:
        return lib
    lib = build_library(task, cfg, log)
    path = library_path(lib.key, root)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, library_bytes(lib.key, lib.settings, lib.primitives))
    return load_library(task, cfg, root=root) or lib


def prepare_roadmap(task: Task, cfg: RoadmapConfig) -> RoadmapConfig:
    """The settings with the library's sha256 filled in, the library built first if it is not in
    the library folder yet (factory.planning.roadmap_library.library_dir)."""
    if cfg.library_sha256 is not None:
        load_library(task, cfg.library, cfg.library_sha256)  # LibraryMismatch if it is not that one
        return cfg
    return replace(cfg, library_sha256=ensure_library(task, cfg.library).sha256)
