"""The `trainer` command: train a policy on a dataset version; `trainer eval` runs it closed loop."""

from __future__ import annotations

import json
import os
import sys
from dataclasses import asdict

from factory.cliargs import Parser, add_eval_args, check_eval_args, eval_task_or_exit, hybrid_or_exit
from trainer.device import add_device_arg, device_or_exit

os.environ.setdefault("MUJOCO_GL", "egl")


# (flag, type, help) of the TrainConfig fields `trainer` can set; the field is the flag's name.
_OVERRIDES = (
    ("--batch-size", int, "windows per training step"),
    ("--lr", float, "peak learning rate"),
    ("--lr-schedule", str, "cosine (decay to 0 at the last step) or constant (a run can be extended)"),
    ("--warmup-steps", int, "steps of linear warm-up"),
    ("--action-horizon", int, "h_a, actions per predicted chunk"),
    ("--execute-horizon", int, "actions executed before replanning in closed loop"),
    ("--val-fraction", float, "share of demos held out for the choice of best.pt (0: train on all)"),
    ("--action-error-every", int, "epochs between held-out action errors"),
    ("--down-dims", str, "U-Net widths, comma-separated, e.g. 48,96,192"),
)


def _field(flag: str) -> str:
    return flag[2:].replace("-", "_")


_HORIZONS = ("action_horizon", "execute_horizon")


def with_overrides(cfg, args, horizons: bool = True):
    """`cfg` with the recipe flags given on the command line (BadTrainConfig for one that cannot
    work); `horizons` False leaves h_a and the execute horizon to a later call (a task may bring
    its own, `with_task_horizons`). Chunks made to not overlap turn the closed loop's ensemble
    and warm start off, as `trainer eval` does."""
    from dataclasses import replace

    from trainer.errors import BadTrainConfig

    given = {_field(f): getattr(args, _field(f)) for f, _, _ in _OVERRIDES if getattr(args, _field(f)) is not None}
    if not horizons:
        given = {k: v for k, v in given.items() if k not in _HORIZONS}
    if any(k in given for k in _HORIZONS):
        h_a = given.get("action_horizon", cfg.action_horizon)
        execute = given.get("execute_horizon", cfg.execute_horizon) or h_a
        if execute >= h_a:
            given.update(ensemble=0.0, warm_start=False)
    dims = given.pop("down_dims", None)
    if dims is not None:
        try:
            widths = tuple(int(x) for x in dims.split(","))
        except ValueError:
            raise BadTrainConfig(f"down_dims must be comma-separated widths, got {dims!r}") from None
        given["model"] = replace(cfg.model, down_dims=widths)
    return replace(cfg, **given)


def _name_flag(message: str) -> str:
    """A config error as one line naming the flag that sets the field it starts with."""
    field = message.split(" ", 1)[0].removeprefix("ModelConfig.")
    flag = "--" + field.replace("_", "-")
    known = {_field(f) for f, _, _ in _OVERRIDES} | {"epochs", "seed", "windows_per_epoch", "delta_power"}
    return f"{flag}: {message}" if field in known else message


def _train(argv) -> int:
    p = Parser(prog="trainer", description="train a goal-conditioned diffusion policy on a dataset version")
    p.add_argument(
        "--dataset",
        required=True,
        action="append",
        help="dataset version, e.g. v3; repeat it to train on several versions of one task",
    )
    p.add_argument(
        "--mix",
        default=None,
        help="weights of the --dataset versions, e.g. 1:5 (each window drawn from a version in that "
        "ratio; default: their windows pooled)",
    )
    p.add_argument("--preset", default="paper", help="paper, cpu, cpu-hour or tiny")
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument(
        "--windows-per-epoch", type=int, default=None, help="training windows per epoch (default: the preset's)"
    )
    p.add_argument(
        "--out",
        default=None,
        help="run folder or s3:// prefix (default <home>/runs/<version>-<preset>-seed<S>; "
        "a bucket home's runs are kept in the bucket and cached locally)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--delta-power",
        type=float,
        default=None,
        help="compand the normalised action offsets z as sign(z)|z|^P, P in (0, 1] (default: the preset's)",
    )
    # Settings of the recipe a preset fixes, for A/B runs (docs/trainer.md, "The recipe"); each
    # is checked with the preset's other settings, and a combination that cannot work is refused.
    for flag, kind, what in _OVERRIDES:
        p.add_argument(flag, type=kind, default=None, help=f"{what} (default: the preset's)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue from the run folder's latest.pt (with the same dataset, preset, epochs, seed, "
        "windows per epoch and workers; refused otherwise)",
    )
    p.add_argument(
        "--home",
        default=None,
        help="dataset home: a folder or s3://bucket/prefix (default $FACTORY_HOME, else ./factory-data)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="training workers under Ray Train (DDP: gloo on CPU, NCCL on GPU); 1 trains in this process",
    )
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    add_device_arg(p)
    p.add_argument(
        "--compile",
        action="store_true",
        help="torch.compile the training step (faster after a compile of a few minutes; needs a C++ compiler on CPU)",
    )
    p.add_argument(
        "--loader-workers",
        type=int,
        default=None,
        help="processes that prepare batches ahead of the step (default: 4 on CUDA, 0 on CPU)",
    )
    p.add_argument(
        "--precision",
        default="auto",
        choices=("auto", "fp32", "bf16"),
        help="the network under bf16 autocast (auto: on CUDA) or in float32",
    )
    p.add_argument(
        "--snapshots",
        default="",
        help="comma-separated training steps at which to keep a "
        "step-NNNNNNN.pt checkpoint (for bench/learning_curve.py)",
    )
    args = p.parse_args(argv)
    if args.epochs is not None and args.epochs < 1:
        p.error("--epochs must be at least 1")
    if args.windows_per_epoch is not None and args.windows_per_epoch < 1:
        p.error("--windows-per-epoch must be at least 1")
    if args.workers < 1:
        p.error("--workers must be at least 1")
    if args.loader_workers is not None and args.loader_workers < 0:
        p.error("--loader-workers must be at least 0")
    if args.workers > 1 and (args.loader_workers is not None or args.precision != "auto"):
        p.error("--loader-workers and --precision are for one worker (--workers 1)")
    if args.workers > 1 and args.compile:
        p.error("--compile is for one worker (--workers 1)")
    try:
        snapshots = tuple(sorted({int(x) for x in args.snapshots.split(",") if x.strip()}))
    except ValueError:
        p.error(f"--snapshots must be comma-separated step counts, got {args.snapshots!r}")
    if any(s < 1 for s in snapshots):
        p.error("--snapshots: step counts must be at least 1")
    # With --workers N the workers run where Ray places them: this process needs no GPU itself.
    device = device_or_exit(p, args.device) if args.workers == 1 else None

    import torch
    from tqdm import tqdm

    from factory.data.format import StoreError
    from factory.data.provenance import code_version
    from factory.data.store import open_store
    from factory.tasks import get_task
    from schemas.manifest import load_manifest
    from trainer.config import preset, with_task_horizons
    from trainer.errors import TrainerError
    from trainer.mix import DataMix, parse_mix
    from trainer.pose_features import for_pose_dim
    from trainer.resume import check_resume, read_checkpoint
    from trainer.runs import run_folder
    from trainer.train import Trainer

    try:
        mix = DataMix(tuple(args.dataset), parse_mix(args.mix, len(args.dataset)))
        cfg = preset(
            args.preset,
            epochs=args.epochs,
            seed=args.seed,
            windows_per_epoch=args.windows_per_epoch,
            delta_power=args.delta_power,
        )
        cfg = with_overrides(cfg, args, horizons=False)
    except ValueError as e:
        p.error(_name_flag(str(e)))
    if args.threads:
        torch.set_num_threads(args.threads)
    if cfg.batch_size % args.workers:
        p.error(f"--workers {args.workers} does not divide the preset's batch size {cfg.batch_size}")
    try:
        store = open_store(args.home)
        man = load_manifest(store, mix.versions[0])
        task = get_task(man.task)
        cfg = with_task_horizons(
            cfg, for_pose_dim(len(man.goal)).name == "planar", task.obs_horizon, task.action_horizon
        )
        cfg = with_overrides(cfg, args)  # a horizon given on the command line beats the task's
        folder = run_folder(store, f"{mix.name}-{cfg.preset}-seed{cfg.seed}", args.out)
        if args.resume and not folder.has("latest.pt"):
            print(f"trainer: error: --resume: no latest.pt in {folder.where}", file=sys.stderr)
            return 2
        if not args.resume and folder.has("latest.pt"):
            print(
                f"trainer: error: {folder.where} already holds a run; pass --resume or another --out", file=sys.stderr
            )
            return 2
        latest = folder.fetch("latest.pt") if args.resume else None
        if args.resume:
            assert latest is not None  # folder.has found it
            # Before any worker starts or any file is written: a resume with another config would
            # continue the checkpoint's schedule and split under other settings (trainer/resume.py).
            ck = read_checkpoint(latest)
            shas = [store.manifest_sha256(v) for v in mix.versions]
            check_resume(ck, folder.where, cfg, mix.name, mix.manifest_sha256(shas), args.workers)
            del ck
        meta = {"code_version": code_version()}
        if args.workers > 1:
            return _train_distributed(args, mix, store, folder, cfg, meta, snapshots)
        out = folder.local
        assert device is not None
        workers = args.loader_workers if args.loader_workers is not None else (4 if device.type == "cuda" else 0)
        bf16 = None if args.precision == "auto" else args.precision == "bf16"
        tr = Trainer(store, mix, cfg, out, meta, device, snapshots, args.compile, loader_workers=workers, bf16=bf16)
        if latest is not None:
            tr.load(latest)
    except (StoreError, TrainerError, ValueError) as e:
        print(f"trainer: error: {_name_flag(str(e))}", file=sys.stderr)
        return 2
    n_params = sum(p.numel() for p in tr.model.parameters())
    print(
        f"{mix.name} ({tr.meta['planner']}, {sum(m.num_demos for m in tr.manifests)} demos, "
        f"{tr.train.num_windows} train windows); "
        f"preset {cfg.preset} (h_o {cfg.obs_horizon}, h_a {cfg.action_horizon}, {tr.train.features.name} poses), "
        f"{n_params / 1e6:.2f} M parameters, {cfg.epochs} epochs x {tr.steps_per_epoch} steps "
        f"on {device.type}; "
        f"run folder {folder.where}",
        file=sys.stderr,
    )
    bar = tqdm(total=tr.total_steps, initial=tr.step, unit="step", file=sys.stderr, dynamic_ncols=True)
    last = {"t": None}

    def progress(t, loss):
        import time

        now = time.perf_counter()
        rate = t.cfg.batch_size / (now - last["t"]) if last["t"] else 0.0
        last["t"] = now
        bar.update(1)
        bar.set_postfix_str(
            f"epoch {t.epoch + 1}/{t.cfg.epochs}, loss {loss:.4f}, lr {t.opt.param_groups[0]['lr']:.2e}, "
            f"{rate:.0f} samples/s"
        )

    out.mkdir(parents=True, exist_ok=True)
    with open(out / "train_log.jsonl", "a") as log:
        best = tr.run(progress, log, on_epoch=lambda record: folder.sync())
    bar.close()
    print(f"{folder.remote}/{best.name}" if folder.remote else best)
    return 0


def _train_distributed(args, mix, store, folder, cfg, meta, snapshots) -> int:
    """`--workers N`: the loop under Ray Train (trainer/distributed.py)."""
    from trainer.distributed import DistributedRun, fit

    run = DistributedRun(
        home=str(store.home),
        version=mix.name,
        weights=mix.weights,
        cfg=cfg.to_dict(),
        local=str(folder.local),
        remote=folder.remote,
        meta=meta,
        threads=args.threads or 1,
        resume=args.resume,
        snapshots=snapshots,
    )
    print(
        f"{mix.name}: preset {cfg.preset}, {cfg.epochs} epochs on {args.workers} workers "
        f"(--device {args.device}, batch {cfg.batch_size // args.workers} each); run folder {folder.where}",
        file=sys.stderr,
    )
    fit(run, args.workers, args.device, store.local)
    print(f"{folder.remote}/best.pt" if folder.remote else folder.local / "best.pt")
    return 0


def _eval(argv) -> int:
    p = Parser(prog="trainer eval", description="closed-loop evaluation of a checkpoint in MuJoCo")
    p.add_argument("--checkpoint", required=True, help="a checkpoint file, or its s3:// URL")
    p.add_argument(
        "--adjust-checkpoint",
        default=None,
        help="the hybrid policy: this checkpoint's policy adjusts the cube from the canonical "
        "orientation nearest the goal, after --checkpoint's brought it there",
    )
    add_eval_args(p)
    p.add_argument(
        "--task",
        default=None,
        help="evaluate on another task of the policy's scene and pose layout (e.g. allegro_hand_hard "
        "goals for a policy trained on allegro_hand_easy data; default: the policy's task)",
    )
    p.add_argument("--video", default=None, help="MP4 of the first episode")
    p.add_argument(
        "--starts-out",
        default=None,
        help="write the state each failed episode stalled at (factory.sim.evaluation.STALL_RULE) to this JSON "
        "file, for `factory generate --starts FILE` (the planner demonstrates from there)",
    )
    from trainer.policy import add_sampling_args

    add_sampling_args(p)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (1 on a loaded machine)")
    add_device_arg(p)
    args = p.parse_args(argv)
    check_eval_args(p, args)
    if args.threads is not None and args.threads < 1:
        p.error("--threads must be at least 1")
    from trainer.runs import checkpoint_or_exit

    checkpoint = checkpoint_or_exit(p, args.checkpoint)  # an s3:// URL is fetched into the cache
    adjust_ck = checkpoint_or_exit(p, args.adjust_checkpoint) if args.adjust_checkpoint else None
    device = device_or_exit(p, args.device)

    import torch

    from factory.sim.evaluation import format_metrics
    from trainer.evaluate import evaluate
    from trainer.policy import load_policy, sampling_or_exit

    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        policy = load_policy(checkpoint, device)
        adjust = load_policy(adjust_ck, device) if adjust_ck else None
    except ValueError as e:
        p.error(str(e))
    policy = sampling_or_exit(p, args, policy)
    adjust = sampling_or_exit(p, args, adjust) if adjust is not None else None
    task = eval_task_or_exit(p, args, policy.meta["task"])
    hybrid = hybrid_or_exit(p, args, adjust is not None, task)
    if adjust is not None and (adjust.meta["task"], adjust.meta["dt"]) != (policy.meta["task"], policy.meta["dt"]):
        p.error(
            f"--adjust-checkpoint: trained on {adjust.meta['task']} at {adjust.meta['dt']} s, --checkpoint on "
            f"{policy.meta['task']} at {policy.meta['dt']} s: a hybrid pair is of one task"
        )
    rc = check_eval_args(
        p, args, policy.cfg.action_horizon, policy.cfg.execute, policy.cfg.ensemble, policy.cfg.warm_start
    )
    if adjust is not None:
        check_eval_args(
            p, args, adjust.cfg.action_horizon, adjust.cfg.execute, adjust.cfg.ensemble, adjust.cfg.warm_start
        )
    res = evaluate(policy, args.episodes, args.seed, rc, task=task, adjust=adjust, hybrid=hybrid)
    m = {
        **res.metrics(),
        "checkpoint": str(args.checkpoint),
        "seed": args.seed,
        "device": device.type,
        "time_limit": res.time_limit,
        "execute": args.execute or policy.cfg.execute,
        "warm_start": rc.warm_start,
        "ensemble": rc.ensemble,
        "inference_steps": policy.cfg.inference_steps,
        "sampler": policy.cfg.sampler,
        "sampler_noise": policy.cfg.sampler_noise,
        "dataset_version": policy.meta.get("dataset_version"),
        "task": task,
        **(
            {
                "adjust_checkpoint": str(args.adjust_checkpoint),
                "adjust_dataset_version": adjust.meta.get("dataset_version"),
                "hybrid": asdict(hybrid),
            }
            if adjust is not None and hybrid is not None
            else {}
        ),
    }
    if args.video:
        from factory.sim.render import Recorded, write_video
        from factory.tasks import get_task

        s = res.trajectories[0]
        n = res.pose_size
        write_video(get_task(task), Recorded(s[:, :n], s[:, n:]), args.video, stride=2)
    if args.starts_out:
        from factory.sim.evaluation import write_stall_states
        from factory.tasks import get_task

        n = write_stall_states(
            args.starts_out, res, get_task(task), {"checkpoint": str(args.checkpoint), "seed": args.seed}
        )
        m["stall_states"] = n
    if not args.json:
        print(format_metrics(m))
    print(json.dumps(m))
    return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["eval"]:
        return _eval(argv[1:])
    return _train(argv)


if __name__ == "__main__":
    sys.exit(main())
