"""The `factory` command line: plan, generate, inspect and serve (it sits on the job service and the core)."""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

from factory.cliargs import Parser


def _cmd_push(args) -> int:
    from factory.sim.push import run_push
    from factory.tasks import get_task

    if args.steps < 1:
        print("factory push: error: --steps must be at least 1", file=sys.stderr)
        return 2
    task = get_task(args.task)
    r = run_push(task, seed=args.seed, steps=args.steps)
    if not args.json:
        x, y, yaw = r.start_pose
        print(f"IiwaBimanual push, seed {r.seed}: cylinder starts at x={x:.3f} m, y={y:.3f} m, yaw={yaw:.3f} rad;")
        print(f"the right arm's first joint sweeps {r.steps} steps of the planner (h = 0.05 s) into it.")
        for name, d, wall in (
            ("planning model (quasi-dynamic, exact QP)", r.plan_displacement, r.plan_wall_s),
            ("MuJoCo (second-order, unsmoothed)", r.mujoco_displacement, r.mujoco_wall_s),
        ):
            print(f"  {name:42s} dx={d[0]:+.4f} m  dy={d[1]:+.4f} m  dyaw={d[2]:+.4f} rad   ({wall * 1e3:.0f} ms)")
        print(
            f"  agreement: direction cosine {r.direction_cosine:.3f}, MuJoCo/plan distance ratio {r.distance_ratio:.2f}, "
            f"max MuJoCo penetration {r.mujoco_max_penetration * 1e3:.2f} mm"
        )
    print(json.dumps(r.to_dict()))
    return 0


def _cmd_plan(args) -> int:
    from dataclasses import replace

    from factory.sim.demo import make_demo
    from factory.sim.render import plot_top_view, write_frames, write_strip, write_video
    from factory.sim.rollout import RolloutConfig
    from factory.tasks import TASKS, UnsupportedPair, UnsupportedSplit, check_pair, check_split, get_task

    if args.strip is not None and not args.strip.endswith(".png"):
        return _usage_error("plan", f"--strip must name a .png file, got {args.strip!r}")
    if args.strip_frames < 1:
        return _usage_error("plan", f"--strip-frames must be at least 1, got {args.strip_frames}")
    planners = TASKS.get(args.task).planners
    if args.planner is None:
        if not planners:
            return _usage_error("plan", f"task {args.task} has no planner yet")
        args.planner = planners[0]
    try:
        check_pair(args.task, args.planner)
    except UnsupportedPair as e:
        return _usage_error("plan", f"--planner: {e}")
    try:
        check_split(args.task, args.split)
    except UnsupportedSplit as e:
        return _usage_error("plan", f"--split: {e}")
    task = get_task(args.task)
    demo = make_demo(
        task, args.planner, args.seed, rollout_cfg=RolloutConfig(execution=args.execution), split=args.split
    )
    s = demo.summary(task)
    if not args.json:
        print(f"{task.name}, planner {s['planner']}, seed {s['seed']}")
        print(
            f"  plan:     reached goal {s['plan_success']}, position error {s['plan_position_error']:.3f} m, "
            f"orientation error {s['plan_orientation_error']:.3f} rad"
        )
        print(
            f"  executed: success {s['success']}, position error {s['position_error']:.3f} m, "
            f"orientation error {s['orientation_error']:.3f} rad"
            + ("" if s["accepted"] else f"  REJECTED: {s['reject_reason']}")
        )
        print(
            f"  {s['num_segments']} contact segments, {s['num_regrasps']} regrasps, {s['num_steps']} recorded "
            f"steps in {s['num_episodes']} chunks; planning {s['plan_seconds']:.2f} s, rollout "
            f"{s['rollout_seconds']:.2f} s"
        )
    # Rendered against the demo's own goal (the ghost cube and the overlay's distance to it): a
    # task that draws one per demo has a placeholder goal of its own.
    task = replace(task, goal=demo.goal)
    if args.video:
        n = write_video(task, demo.rollout, args.video)
        print(f"  video: {args.video} ({n} frames)", file=sys.stderr if args.json else sys.stdout)
    if args.frames:
        n = write_frames(task, demo.rollout, args.frames)
        print(f"  frames: {args.frames} ({n} PNG files)", file=sys.stderr if args.json else sys.stdout)
    if args.strip:
        n = write_strip(task, demo.rollout, args.strip, n=args.strip_frames)
        print(f"  strip: {args.strip} ({n} frames)", file=sys.stderr if args.json else sys.stdout)
    if args.plot:
        plot_top_view(task, demo.rollout, args.plot, f"{task.name}, {args.planner}, seed {args.seed}")
        print(f"  plot: {args.plot}", file=sys.stderr if args.json else sys.stdout)
    print(json.dumps(s))
    return 0


def _usage_error(cmd: str, message: str) -> int:
    print(f"factory {cmd}: error: {message}", file=sys.stderr)
    return 2


def _job_spec(args):
    """The JobSpec from command-line flags, or a one-line message naming the bad flag."""
    from pydantic import ValidationError

    from schemas.job import JobSpec

    values = {
        "task": args.task,
        "planner": args.planner,
        "num_demos": args.num_demos,
        "seed": args.seed,
        "workers": args.workers,
        "shard_size": args.shard_size,
        "max_attempts_factor": args.max_attempts_factor,
        "name": args.name,
        "execution": args.execution,
        "split": args.split,
        "no_reset": getattr(args, "no_reset", None),
    }
    if getattr(args, "starts", None):
        starts, problem = _read_starts(args.starts)
        if problem:
            return None, f"--starts: {problem}"
        values["starts"] = starts
    try:
        return JobSpec(**{k: v for k, v in values.items() if v is not None}), None
    except ValidationError as e:
        err = e.errors()[0]
        flag = "--" + str(err["loc"][0]).replace("_", "-") if err["loc"] else "spec"
        return None, f"{flag}: {err['msg']} (got {err.get('input')!r})"


def _read_starts(path: str) -> tuple[list | None, str | None]:
    """Start states from a JSON file: a list of states, or an object with a "starts" list (what
    `trainer eval --starts-out` and `factory dagger`'s round-R-stalls.json hold)."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        return None, f"cannot read {path}: {e}"
    starts = doc.get("starts") if isinstance(doc, dict) else doc
    if not isinstance(starts, list) or not starts:
        return None, f"{path} holds no list of start states (a JSON list, or an object with a 'starts' list)"
    return starts, None


def _libraries_in(home: str | None) -> None:
    """Roadmap libraries go into a local home's roadmap/ folder (a bucket home keeps them in the
    default local one; docs/roadmap.md), for this process and the Ray workers it starts."""
    from factory.planning.roadmap_library import DIR_ENV

    home = home or os.environ.get("FACTORY_HOME")
    if home and "://" not in home:
        os.environ.setdefault(DIR_ENV, str(Path(home) / "roadmap"))


def _cmd_roadmap(args) -> int:
    from factory.planning.registry import task_settings
    from factory.planning.roadmap_library import LibraryBuildFailed, library_dir, library_path, load_library
    from factory.sim.demo import planner_config
    from factory.sim.primitives import ensure_library
    from factory.tasks import get_task

    _libraries_in(args.home)
    task = get_task(args.task)
    lib_cfg = task_settings(task, "roadmap").library
    if args.action == "show":
        lib = load_library(task, lib_cfg)
        if lib is None:
            print(f"no roadmap library for {args.task} in {library_dir()} (build it: factory roadmap build)")
            return 1
    else:
        if args.rebuild:
            library_path(lib_cfg.key(task)).unlink(missing_ok=True)
        t0 = time.perf_counter()
        try:
            lib = ensure_library(task, lib_cfg, log=None if args.quiet else lambda m: print(m, file=sys.stderr))
        except LibraryBuildFailed as e:
            print(f"factory roadmap: {e}", file=sys.stderr)
            return 1
        print(f"{time.perf_counter() - t0:.0f} s", file=sys.stderr)
    planner_config(task, "roadmap")  # the settings a job will record: the same library
    summary = {
        "task": args.task,
        "key": lib.key,
        "sha256": lib.sha256,
        "path": str(library_path(lib.key)),
        "primitives": {
            f"{k}/{s}": {"segments": len(p.segments), "validated": p.validated}
            for (k, s), p in sorted(lib.primitives.items())
        },
    }
    print(json.dumps(summary, indent=1))
    return 0


JOB_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def _cmd_generate(args) -> int:
    spec, problem = _job_spec(args)
    if problem:
        return _usage_error("generate", problem)
    if args.job_id is not None and not JOB_ID.match(args.job_id):
        return _usage_error(
            "generate",
            f"--job-id: 1-64 letters, digits, '.', '_' or '-', starting with a letter or digit (got {args.job_id!r})",
        )
    _libraries_in(args.home)
    import signal

    # Ctrl-C must cancel the job even when this process inherited SIGINT as ignored (started by a
    # non-interactive shell with `&`, as CI runners do), where Python installs no handler.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    from tqdm import tqdm

    from api.report import format_table
    from schemas.api import DatasetSummary
    from workers.errors import JobCancelled, JobFailed
    from workers.job import run_job

    bar = tqdm(
        total=spec.num_demos, unit="demo", desc="accepted", file=sys.stderr, dynamic_ncols=True, disable=args.quiet
    )

    def on_progress(p):
        bar.n = min(p.accepted, spec.num_demos)
        bar.set_postfix_str(
            f"attempted {p.attempted}, rejected {p.rejected}"
            + (f", discarded {p.discarded}" if p.discarded else "")
            + f", {p.demos_per_minute:.1f} attempts/min"
        )

    token = None
    if args.job_id is not None:  # a named run keeps its finished shards when stopped
        from workers.job import CancelToken

        token = CancelToken()
        token.keep_staging = True
    try:
        result = run_job(spec, args.home, job_id=args.job_id, on_progress=on_progress, cancel=token)
    except JobFailed as e:
        bar.close()
        print(f"factory generate: failed, nothing published: {e}", file=sys.stderr)
        return 1
    except JobCancelled:
        bar.close()
        kept = f"; the finished shards are kept: run it again with --job-id {args.job_id} to resume" if token else ""
        print(f"factory generate: interrupted, nothing published{kept}", file=sys.stderr)
        return 130
    bar.n = spec.num_demos
    bar.close()
    man = result.manifest
    gen = man.generation
    print(
        f"{'already published as' if result.already_published else 'published'} {man.version}: "
        f"{man.num_demos} demos ({man.num_demos_attempted} attempted, "
        f"rejected: {man.rejected or 'none'}"
        + (f"; {gen.discarded_attempts} finished past the last demo, discarded" if gen.discarded_attempts else "")
        + f"), {man.num_steps} steps, "
        f"{gen.wall_seconds:.1f} s, {gen.demos_per_minute or 0:.1f} attempts/min"
    )
    print(format_table([DatasetSummary.from_manifest(man)]))
    print(man.version)
    return 0


def _store(args):
    from factory.data.store import open_store

    return open_store(args.home)


def _cmd_datasets(args) -> int:
    from api.report import format_lineage, format_list, format_table
    from factory.data.format import StoreError
    from schemas.api import DatasetSummary
    from schemas.manifest import load_all, load_manifest

    try:
        store = _store(args)
    except StoreError as e:
        return _usage_error(f"datasets {args.action}", str(e))

    def summary(version: str) -> DatasetSummary:
        return DatasetSummary.from_manifest(load_manifest(store, version))

    try:
        if args.action == "list":
            readable, unreadable = load_all(store)
            sums = [DatasetSummary.from_manifest(m) for m in readable]
            if args.json:
                print(json.dumps([s.model_dump(mode="json") for s in sums]))
            elif not sums and not unreadable:
                print(f"no datasets in {store.url}")
            elif sums:
                print(format_list(sums))
            for why in unreadable.values():  # one old version does not hide the others
                print(f"factory datasets list: {why}", file=sys.stderr)
        elif args.action == "show":
            if args.json:
                print(json.dumps(store.manifest(args.version)))
                return 0
            man = load_manifest(store, args.version)
            print(f"{man.version}  {store.location(args.version)}")
            print(format_table([DatasetSummary.from_manifest(man)]))
            made = f"job {man.job.model_dump_json()}" if man.job is not None else f"derived ({man.job_id})"
            print(f"code {man.code_version.git_commit} (dirty: {man.code_version.dirty}), {made}")
            if man.lineage is not None:
                print(format_lineage(man))
            print("fields:")
            for name, st in man.fields.items():
                line = f"  {name:26} {str(tuple(st.shape)):14} {st.dtype}"
                if st.mean is not None:
                    line += "  mean " + " ".join(f"{x:+.3f}" for x in st.mean[:8])
                print(line)
        elif args.action == "verify":
            problems = store.verify(args.version)
            n = len(store.manifest(args.version)["files"])
            if problems:
                for p in problems:
                    print(f"{args.version}: {p}")
                print(f"{args.version}: FAILED ({len(problems)} problems in {n} files)")
                return 1
            print(f"{args.version}: OK ({n} files match their sha256)")
        elif args.action == "compare":
            print(format_table([summary(v) for v in args.versions]))
        elif args.action == "render":
            from api.demo_data import demo_clips
            from factory.sim.render import write_video
            from factory.tasks import get_task

            if not args.out.endswith(".mp4"):
                return _usage_error("datasets render", f"--out must name an .mp4 file, got {args.out!r}")
            clips = demo_clips(store, args.version, args.demo)
            shown = list(clips) if args.planned else [clips[0]]
            task = get_task(store.manifest(args.version)["task"])
            n = write_video(task, shown, args.out, width=args.width, height=args.height, stride=args.stride)
            print(f"{args.version} demo {args.demo}: {n} frames to {args.out}")
        elif args.action == "export":
            from factory.data.export import export

            path = export(store, args.version, args.format, Path(args.out), videos=args.videos)
            print(f"{args.version} exported as {args.format} to {path}")
        elif args.action == "gc":
            if args.grace_hours < 0:
                return _usage_error("datasets gc", "--grace-hours must be at least 0")
            removed = store.gc(grace_s=args.grace_hours * 3600.0)
            for r in removed:
                print(f"removed {r}")
            print(f"{len(removed)} unreferenced prefixes removed from {store.url}")
    except StoreError as e:
        return _usage_error(f"datasets {args.action}", str(e))
    return 0


def _derive_rule(args):
    """The DeriveRule of `datasets derive`'s flags, or a one-line message naming the bad flag."""
    from pydantic import ValidationError

    from schemas.derive import ChunkFilter, DemoFilter, DeriveRule, parse_condition, parse_keep

    try:
        where = [DemoFilter(measure=m, op=o, value=v) for m, o, v in map(parse_condition, args.where)]
    except (ValueError, ValidationError) as e:
        return None, f"--where: {_first_error(e)}"
    try:
        chunks = [ChunkFilter(measure=m, op=o, value=v) for m, o, v in map(parse_condition, args.where_chunk)]
    except (ValueError, ValidationError) as e:
        return None, f"--where-chunk: {_first_error(e)}"
    if args.keep_lowest and args.keep_highest:
        return None, "--keep-lowest and --keep-highest exclude each other"
    keep = None
    try:
        if args.keep_lowest or args.keep_highest:
            keep = parse_keep(args.keep_lowest or args.keep_highest, lowest=bool(args.keep_lowest))
    except (ValueError, ValidationError) as e:
        return None, f"--keep-{'lowest' if args.keep_lowest else 'highest'}: {_first_error(e)}"
    try:
        weights = None if args.weights is None else [float(x) for x in args.weights.split(":")]
    except ValueError:
        return None, f"--weights: weights separated by ':' (e.g. 1:5), got {args.weights!r}"
    try:
        return DeriveRule(
            sources=args.versions, where=where, where_chunk=chunks, keep=keep, weights=weights, name=args.name
        ), None
    except ValidationError as e:
        flag = {"sources": "version", "weights": "--weights", "name": "--name"}
        msg = _first_error(e)
        # The rule's own checks (model-level: no location) concern the weights or the versions.
        loc = str(e.errors()[0]["loc"][0]) if e.errors()[0]["loc"] else ("weights" if "weight" in msg else "sources")
        return None, f"{flag.get(loc, 'rule')}: {msg}"


def _first_error(e) -> str:
    from pydantic import ValidationError

    if isinstance(e, ValidationError):
        return e.errors()[0]["msg"].removeprefix("Value error, ")
    return str(e)


def _cmd_derive(args) -> int:
    from api.report import format_lineage, format_table
    from factory.data.format import StoreError
    from schemas.api import DatasetSummary
    from workers.derive import derive

    rule, problem = _derive_rule(args)
    if problem:
        return _usage_error("datasets derive", problem)
    try:
        res = derive(rule, store=_store(args))
    except StoreError as e:
        return _usage_error("datasets derive", str(e))
    man = res.manifest
    assert man.lineage is not None  # every derived version has one
    if args.json:
        print(
            json.dumps(
                {
                    "version": res.version,
                    "already_published": res.already_published,
                    **man.lineage.model_dump(mode="json"),
                }
            )
        )
        return 0
    said = "already published as" if res.already_published else "published"
    print(f"{said} {res.version}: {man.num_demos} of {res.candidates} demos, {man.num_steps} steps")
    print(format_lineage(man))
    print(format_table([DatasetSummary.from_manifest(man)]))
    print(res.version)
    return 0


def _cmd_dagger(args) -> int:
    from api.dagger import BadDaggerConfig, DaggerConfig, format_rounds, run_dagger
    from factory.data.format import StoreError
    from schemas.manifest import load_manifest

    try:
        cfg = DaggerConfig(
            rounds=args.rounds,
            preset=args.preset,
            epochs=args.epochs,
            windows_per_epoch=args.windows_per_epoch,
            train_seed=args.seed,
            collect_episodes=args.collect_episodes,
            collect_seed=args.collect_seed,
            heldout_episodes=args.episodes,
            heldout_seed=args.eval_seed,
            corrections=args.corrections,
            job_seed=args.job_seed,
            workers=args.workers,
            time_limit=args.time_limit,
        )
    except BadDaggerConfig as e:
        return _usage_error("dagger", str(e))
    if args.checkpoint is not None and not Path(args.checkpoint).is_file():
        return _usage_error("dagger", f"--checkpoint: no file {args.checkpoint}")
    try:
        store = _store(args)
        man = load_manifest(store, args.dataset)
    except StoreError as e:
        return _usage_error("dagger", f"--dataset: {e}")
    from factory.tasks import get_task

    if get_task(man.task).pose_size != 3:
        return _usage_error(
            "dagger",
            f"--dataset {args.dataset} is task {man.task}: planner-in-the-loop rounds need a planner that plans "
            "from any state (IiwaBimanual's greedy and rrt); the roadmap planner plans from canonical orientations",
        )
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    out = Path(args.out) if args.out else Path(store.local) / "dagger" / f"{args.dataset}-seed{args.seed}"
    if (out / "dagger.json").exists():
        return _usage_error("dagger", f"{out} already holds a DAgger run; pass another --out")
    _libraries_in(args.home)
    try:
        reports = run_dagger(
            store,
            args.dataset,
            cfg,
            out,
            Path(args.checkpoint) if args.checkpoint else None,
            say=lambda line: print(line, file=sys.stderr, flush=True),
        )
    except StoreError as e:
        return _usage_error("dagger", str(e))
    print(format_rounds(reports))
    print(out / "dagger.json")
    return 0


def _cmd_serve(args) -> int:
    import uvicorn

    from api.app import create_app
    from cluster.ray_runtime import shutdown_ray

    _libraries_in(args.home)
    from factory.data.format import StoreError

    try:
        app = create_app(args.home, host=args.host, max_running=args.max_jobs)
    except (RuntimeError, StoreError) as e:
        return _usage_error("serve", str(e))
    print(
        f"contact-factory service on http://{args.host}:{args.port}/ (API docs at /docs), home {app.state.store.home}",
        file=sys.stderr,
        flush=True,
    )
    try:
        uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level, timeout_graceful_shutdown=10)
    finally:
        shutdown_ray()
    return 0


def _derive_parser(ds_sub, home_help: str) -> None:
    from schemas.derive import CHUNK_MEASURES, DEMO_MEASURES

    d = ds_sub.add_parser(
        "derive",
        help="a new version from published ones: filter, keep the most consistent, merge, weigh",
        description="Publish a version derived from one or more versions of one task: its demos pass every "
        "--where, their chunks every --where-chunk, then --keep-lowest/--keep-highest ranks them. Data is "
        "copied; the manifest's lineage names the sources, the rule and each demo's source demo. Demo measures: "
        + "; ".join(f"{k}: {v}" for k, v in DEMO_MEASURES.items())
        + ". Chunk measures: "
        + "; ".join(f"{k}: {v}" for k, v in CHUNK_MEASURES.items())
        + ".",
    )
    d.add_argument("versions", nargs="+", metavar="version", help="the source versions (several: a merge)")
    d.add_argument("--where", action="append", default=[], help="a demo filter, e.g. 'negative_segments == 0'")
    d.add_argument("--where-chunk", action="append", default=[], help="a chunk filter, e.g. 'progress >= 0'")
    d.add_argument("--keep-lowest", default=None, metavar="MEASURE:FRACTION", help="e.g. entropy:0.5")
    d.add_argument("--keep-highest", default=None, metavar="MEASURE:FRACTION")
    d.add_argument("--weights", default=None, help="training weights of the sources, e.g. 1:5")
    d.add_argument("--name", default=None, help="an optional label recorded in the rule")
    d.add_argument("--json", action="store_true", help="machine-readable output")
    d.add_argument("--home", default=None, help=home_help)
    d.set_defaults(func=_cmd_derive)


def build_parser() -> argparse.ArgumentParser:
    from factory.planning.registry import PLANNERS
    from factory.sim.rollout import EXECUTION_MODES
    from factory.tasks import TASKS
    from factory.tasks.base import SPLITS

    split_help = "the paper's data split of a task with per-demo goals (default: the task's own start and goal rule)"
    p = Parser(prog="factory", description="contact-factory: planner-made demonstrations")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    push = sub.add_parser("push", help="run a scripted push in the planning model and MuJoCo side by side")
    # The scripted push sweeps an IiwaBimanual arm joint; the other tasks have no such script.
    push.add_argument("--task", choices=("iiwa_bimanual",), default="iiwa_bimanual")
    push.add_argument("--seed", type=int, default=0)
    push.add_argument("--steps", type=int, default=15)
    push.add_argument("--json", action="store_true", help="print only the JSON summary")
    push.set_defaults(func=_cmd_push)

    plan = sub.add_parser("plan", help="plan one demo and execute it in MuJoCo")
    plan.add_argument("--task", choices=TASKS.names(), default="iiwa_bimanual")
    plan.add_argument(
        "--planner", choices=PLANNERS.names(), default=None, help="default: the task's first planner (greedy, rrt)"
    )
    plan.add_argument("--seed", type=int, default=0)
    plan.add_argument(
        "--execution",
        choices=EXECUTION_MODES,
        default="closed-loop",
        help="replay the plan's commands, or command each contact step from the executed state",
    )
    plan.add_argument("--split", choices=SPLITS, default=None, help=split_help)
    plan.add_argument("--json", action="store_true", help="print only the JSON summary")
    plan.add_argument("--video", metavar="PATH.mp4", help="render the executed demo offscreen to an MP4")
    plan.add_argument("--frames", metavar="DIR", help="render the executed demo as PNG frames")
    plan.add_argument(
        "--strip", metavar="PATH.png", help="frames of the executed demo spread evenly over it, side by side in one PNG"
    )
    plan.add_argument("--strip-frames", type=int, default=8, metavar="N", help="frames in the --strip (default 8)")
    plan.add_argument("--plot", metavar="PATH.png", help="top view of the object path, planned vs executed")
    plan.set_defaults(func=_cmd_plan)

    home_help = "dataset home: a folder or s3://bucket/prefix (default $FACTORY_HOME, else ./factory-data)"
    gen = sub.add_parser("generate", help="generate N accepted demos on Ray workers and publish the next version")
    gen.add_argument("--task", default="iiwa_bimanual", help=f"one of: {', '.join(TASKS.names())}")
    gen.add_argument(
        "--planner", default=None, help=f"one of: {', '.join(PLANNERS.names())} (default: the task's first planner)"
    )
    gen.add_argument("--num-demos", type=int, required=True, help="accepted demos to publish")
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--execution", default=None, help=f"one of: {', '.join(EXECUTION_MODES)} (default closed-loop)")
    gen.add_argument("--split", default=None, help=f"one of: {', '.join(SPLITS)}; {split_help}")
    gen.add_argument(
        "--no-reset",
        default=None,
        help="off, record or require: also run each whole plan once in MuJoCo without resets, record its "
        "outcome per demo, and with require accept only demos whose whole plan met the goal so "
        "(default: record for the roadmap planner, off otherwise)",
    )
    gen.add_argument("--workers", type=int, default=None, help="shards run at once (default 2)")
    gen.add_argument("--shard-size", type=int, default=None, help="demo attempts per shard (default 2)")
    gen.add_argument(
        "--max-attempts-factor",
        type=float,
        default=None,
        help="give up after num-demos x this many attempts (default 3)",
    )
    gen.add_argument(
        "--starts",
        default=None,
        help="a JSON file of start states to plan from instead of the task's sampler (a list, or an "
        "object with a 'starts' list: each an object pose, or a pose and the robot's joints)",
    )
    gen.add_argument("--name", default=None, help="an optional label recorded in the manifest")
    gen.add_argument(
        "--job-id",
        default=None,
        help="a name for the run: a run stopped (Ctrl-C, a killed machine) keeps its finished shards "
        "and the same command with the same --job-id resumes from them; once published, it returns "
        "that version",
    )
    gen.add_argument("--home", default=None, help=home_help)
    gen.add_argument("--quiet", action="store_true", help="no progress bar")
    gen.set_defaults(func=_cmd_generate)

    rm = sub.add_parser("roadmap", help="build or show the roadmap planner's primitive library (AllegroHand)")
    rm.add_argument("action", choices=("build", "show"))
    rm.add_argument(
        "--task", choices=[t for t in TASKS.names() if "roadmap" in TASKS.get(t).planners], default="allegro_hand_easy"
    )
    rm.add_argument("--home", default=None, help="a local dataset home: the library goes into its roadmap/ folder")
    rm.add_argument("--rebuild", action="store_true", help="build again even if the library exists")
    rm.add_argument("--quiet", action="store_true")
    rm.set_defaults(func=_cmd_roadmap)

    srv = sub.add_parser(
        "serve", help="the job service and dashboard (FastAPI on uvicorn, embedded Ray or $RAY_ADDRESS)"
    )
    srv.add_argument("--host", default="127.0.0.1", help="bind address; anything but loopback needs $FACTORY_API_TOKEN")
    srv.add_argument("--port", type=int, default=8000)
    srv.add_argument("--home", default=None, help=home_help)
    srv.add_argument("--max-jobs", type=int, default=4, help="jobs run at once; more wait queued")
    srv.add_argument("--log-level", default="warning")
    srv.set_defaults(func=_cmd_serve)

    dg = sub.add_parser(
        "dagger",
        help="planner-in-the-loop rounds: train, find where the policy stalls, plan from there, merge, retrain",
        description="DAgger with the planner as the expert (api/dagger.py). Each round trains on the current "
        "version (the same steps every round), evaluates on the held-out start states of --eval-seed, "
        "evaluates on collection starts of their own, plans a correction from the state each failed "
        "collection episode stalled at, and derives current + corrections as the next version.",
    )
    dg.add_argument("--dataset", required=True, help="the version round 0 trains on, e.g. v3")
    dg.add_argument("--rounds", type=int, default=2, help="correction rounds (default 2)")
    dg.add_argument("--checkpoint", default=None, help="round 0's policy, already trained on --dataset")
    dg.add_argument("--preset", default="cpu", help="training preset (default cpu)")
    dg.add_argument("--epochs", type=int, default=None)
    dg.add_argument("--windows-per-epoch", type=int, default=None)
    dg.add_argument("--seed", type=int, default=0, help="training seed (every round)")
    dg.add_argument("--episodes", type=int, default=100, help="held-out evaluation episodes per round")
    dg.add_argument("--eval-seed", type=int, default=424242, help="held-out start states (the same every round)")
    dg.add_argument("--collect-episodes", type=int, default=50, help="collection episodes per round")
    dg.add_argument("--collect-seed", type=int, default=7000, help="round r collects on seed + r")
    dg.add_argument("--corrections", type=int, default=None, help="corrections per round at most")
    dg.add_argument("--job-seed", type=int, default=9000, help="round r's correction job has seed + r")
    dg.add_argument("--workers", type=int, default=2, help="planning workers of the correction jobs")
    dg.add_argument("--time-limit", type=float, default=None, help="s per evaluation episode (default: the task's)")
    dg.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    dg.add_argument("--out", default=None, help="output folder (default <home>/dagger/<version>-seed<S>)")
    dg.add_argument("--home", default=None, help=home_help)
    dg.set_defaults(func=_cmd_dagger)

    ds = sub.add_parser("datasets", help="list, show, verify, compare and derive published dataset versions")
    ds_sub = ds.add_subparsers(dest="action", required=True, parser_class=Parser)
    _derive_parser(ds_sub, home_help)
    for name, helptext in (
        ("list", "every published version, one line each"),
        ("show", "one version's manifest, statistics and entropy summary"),
        ("verify", "check every file of a version against its sha256"),
        ("compare", "two or more versions side by side"),
        ("gc", "remove staging and version objects that no ref names, after a grace period"),
        ("export", "write a version as a LeRobot (v3.0) or Diffusion Policy (Zarr 2) dataset"),
        ("render", "an MP4 of one published demo, executed beside planned"),
    ):
        a = ds_sub.add_parser(name, help=helptext)
        if name in ("show", "verify", "export", "render"):
            a.add_argument("version", help="v1, v2, ...")
        if name == "compare":
            a.add_argument("versions", nargs="+", metavar="version")
        if name in ("list", "show"):
            a.add_argument("--json", action="store_true", help="machine-readable output")
        if name == "export":
            from factory.data.export import FORMATS

            a.add_argument("--format", required=True, choices=FORMATS)
            a.add_argument("--out", required=True, help="a new or empty folder")
            a.add_argument(
                "--videos",
                action="store_true",
                help="LeRobot: every step rendered into an MP4 image feature (about 15 ms a frame)",
            )
        if name == "render":
            a.add_argument("--demo", type=int, default=0, help="demo index (0 to num_demos - 1)")
            a.add_argument("--out", required=True, help="the MP4 to write")
            a.add_argument("--executed-only", dest="planned", action="store_false", help="no planned panel")
            a.add_argument("--width", type=int, default=640, help="width of each panel")
            a.add_argument("--height", type=int, default=480)
            a.add_argument("--stride", type=int, default=2, help="show every k-th sample (k times real time)")
        if name == "gc":
            a.add_argument(
                "--grace-hours",
                type=float,
                default=24.0,
                help="keep unreferenced objects younger than this: they may be a live publisher's (bucket homes)",
            )
        a.add_argument("--home", default=None, help=home_help)
        a.set_defaults(func=_cmd_datasets)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
