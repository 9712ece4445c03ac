"""`policy-server` and `policy-client`: bad arguments get a one-line message and exit status 2."""

from __future__ import annotations

import json
import sys
from dataclasses import asdict

from factory.cliargs import Parser, add_eval_args, check_eval_args, hybrid_or_exit


def server_main(argv=None) -> int:
    p = Parser(prog="policy-server", description="serve a trained checkpoint over REST and a msgpack WebSocket")
    p.add_argument("--checkpoint", required=True, help="a checkpoint file, or its s3:// URL")
    p.add_argument(
        "--adjust-checkpoint",
        default=None,
        help="serve a hybrid pair: this checkpoint answers requests with policy=adjust",
    )
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8100)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads for inference")
    p.add_argument("--log-level", default="warning")
    from trainer.device import add_device_arg, device_or_exit  # torch: the server's side only
    from trainer.policy import add_sampling_args

    add_device_arg(p)
    add_sampling_args(p)
    args = p.parse_args(argv)
    if not 0 < args.port < 65536:
        p.error("--port must be in 1..65535")
    if args.threads is not None and args.threads < 1:
        p.error("--threads must be at least 1")
    from trainer.runs import checkpoint_or_exit

    checkpoint = checkpoint_or_exit(p, args.checkpoint)  # an s3:// URL is fetched into the cache
    adjust = checkpoint_or_exit(p, args.adjust_checkpoint) if args.adjust_checkpoint else None
    device = device_or_exit(p, args.device)

    import torch
    import uvicorn

    from deploy.server import create_app
    from trainer.errors import BadTrainConfig
    from trainer.policy import sampling_error, sampling_of

    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        app = create_app(checkpoint, args.host, device=device, adjust=adjust, sampling=sampling_of(args))
    except BadTrainConfig as e:
        p.error(sampling_error(e))
    except (RuntimeError, ValueError, KeyError) as e:
        p.error(str(e))
    print(f"policy-server: {args.checkpoint} on http://{args.host}:{args.port} (WebSocket /ws)", flush=True)
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level, ws_max_size=8 * 1024 * 1024)
    return 0


def client_main(argv=None) -> int:
    p = Parser(
        prog="policy-client", description="drive the MuJoCo execution model in closed loop through a policy server"
    )
    p.add_argument("--sim", required=True, help="task to simulate (must match the served policy)")
    p.add_argument("--server", default="ws://127.0.0.1:8100", help="ws://host:port or http://host:port")
    p.add_argument("--transport", choices=("ws", "rest"), default="ws")
    p.add_argument("--token", default=None, help="bearer token (default $POLICY_SERVER_TOKEN)")
    add_eval_args(p)
    args = p.parse_args(argv)
    check_eval_args(p, args)

    import os

    from deploy.client import PolicyServerError, connect
    from factory.sim.evaluation import Actor, format_metrics, rollout
    from factory.tasks import TASKS

    if args.sim not in TASKS:
        p.error(f"--sim: unknown task {args.sim!r}; known tasks: {', '.join(TASKS.names())}")
    try:
        client = connect(args.server, args.token or os.environ.get("POLICY_SERVER_TOKEN"), args.transport)
    except PolicyServerError as e:
        p.error(f"--server {args.server}: {e}")
    except OSError as e:
        p.error(f"--server {args.server}: cannot connect ({e})")
    with client:
        md = client.metadata
        if md["task"] != args.sim:
            p.error(f"--sim {args.sim}: the server's policy is for {md['task']}")
        rc = check_eval_args(
            p, args, md["action_horizon"], md["execute_horizon"], md.get("ensemble", 0.0), md.get("warm_start", False)
        )
        adj = md.get("adjust")
        hybrid = hybrid_or_exit(p, args, adj is not None, args.sim)
        if adj is not None:
            check_eval_args(
                p,
                args,
                adj["action_horizon"],
                adj["execute_horizon"],
                adj.get("ensemble", 0.0),
                adj.get("warm_start", False),
            )

        def act(obs, goal, seed, init):
            return client.act(obs, goal, seed, init)[0]

        def act_adjust(obs, goal, seed, init):
            return client.act(obs, goal, seed, init, policy="adjust")[0]

        second = None
        if adj is not None:
            second = Actor(act_adjust, adj["obs_horizon"], adj["action_horizon"], adj["execute_horizon"])
        res = rollout(
            act,
            args.sim,
            md["step_seconds"],
            md["obs_horizon"],
            md["action_horizon"],
            args.episodes,
            args.seed,
            rc,
            execute_default=md["execute_horizon"],
            adjust=second,
            hybrid=hybrid,
        )
    m = {
        **res.metrics(),
        "server": args.server,
        "transport": args.transport,
        "seed": args.seed,
        "time_limit": res.time_limit,
        "execute": args.execute or md["execute_horizon"],
        "warm_start": rc.warm_start,
        "ensemble": rc.ensemble,
        "inference_steps": md["inference_steps"],
        "sampler": md.get("sampler", "ddpm"),  # a server older than the field samples so
        "sampler_noise": md.get("sampler_noise", "chunk"),
        "dataset_version": md["dataset_version"],
        "checkpoint_sha256": md["checkpoint_sha256"],
        "task": args.sim,
        **(
            {
                "adjust_checkpoint_sha256": adj["checkpoint_sha256"],
                "adjust_dataset_version": adj["dataset_version"],
                "hybrid": asdict(hybrid),
            }
            if adj is not None and hybrid is not None
            else {}
        ),
    }
    if not args.json:
        print(format_metrics(m))
    print(json.dumps(m))
    return 0


if __name__ == "__main__":
    sys.exit(server_main() if sys.argv[1:2] != ["client"] else client_main(sys.argv[2:]))
