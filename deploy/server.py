"""The policy server: one checkpoint behind REST and a msgpack WebSocket, for robots and simulators.

Routes: `GET /healthz`, `GET /metadata`, `POST /act` (JSON), `WS /ws` (msgpack frames; the first
frame the server sends is the metadata, then one reply per request, an error frame
{"error": {"field", "message"}} for a bad one, and the connection stays open). The model runs in
a worker thread under a lock, so the event loop keeps answering health checks during inference.
"""

from __future__ import annotations

import asyncio
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
from fastapi import Body, Depends, FastAPI, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError

from api.limits import RequestLimits
from api.security import TokenGuard
from deploy.codec import CodecError, packb, unpackb
from deploy.validation import MAX_BATCH, ActInput, InputError, Spaces, check_request
from factory.data.store import sha256_file
from schemas.policy import ActRequest, ActResponse, AdjustMetadata, Health, Metadata, Space
from trainer.policy import Policy, Sampling

TOKEN_ENV = "POLICY_SERVER_TOKEN"
MAX_FRAME = 4 * 1024 * 1024  # bytes; a batch of 256 observations is about 50 kB
# JSON bytes allowed per number of an /act body: the longest float repr Python writes
# ("-2.2250738585072014e-308", 24 characters) and ", ", with room left for indentation.
JSON_BYTES_PER_NUMBER = 40


def max_act_body(spaces: Spaces) -> int:
    """The /act body limit in bytes: a full batch (MAX_BATCH) of observation histories, goals and
    warm-start chunks at JSON_BYTES_PER_NUMBER each, plus 64 kB for brackets and field names."""
    per_item = spaces.h_o * spaces.state_dim + spaces.goal_dim + spaces.h_a * spaces.action_dim
    return MAX_BATCH * per_item * JSON_BYTES_PER_NUMBER + 64 * 1024


# The names and units of an object pose in each layout (trainer/pose_features.py).
POSE_NAMES = {
    "planar": (["x", "y", "yaw"], "m, m, rad (yaw unwrapped)"),
    "se3": (["x", "y", "z", "qx", "qy", "qz", "qw"], "m, m, m, unit quaternion (x, y, z, w; either sign)"),
}


@dataclass
class Served:
    """The loaded policies (one, or a hybrid pair: "main" and "adjust") and what the server says about them."""

    policies: dict[str, Policy]
    spaces: dict[str, Spaces]
    metadata: Metadata
    lock: threading.Lock

    @property
    def policy(self) -> Policy:
        return self.policies["main"]

    def infer(self, x: ActInput) -> tuple[np.ndarray, int, float]:
        """(actions (B, h_a, A), seed used, inference ms) for a validated request."""
        seed = x.seed if x.seed is not None else secrets.randbelow(2**53)
        with self.lock:  # one inference at a time: on a few CPU cores parallel calls only slow each other
            t0 = time.perf_counter()
            a = self.policies[x.policy].act(x.obs, x.goal, torch.Generator().manual_seed(seed), x.init)
            ms = (time.perf_counter() - t0) * 1e3
        return a.astype(np.float32), seed, ms


def _spaces(policy: Policy) -> Spaces:
    cfg = policy.cfg
    return Spaces(cfg.obs_horizon, policy.state_dim, cfg.action_horizon, policy.action_dim, policy.goal_dim)


def _observation(policy: Policy, joints: list[str]) -> Space:
    names, unit = POSE_NAMES[policy.features.name]
    return Space(shape=[policy.cfg.obs_horizon, policy.state_dim], names=[*names, *joints], unit=f"{unit}, rad")


def load_served(
    checkpoint: str | Path,
    device: str | torch.device = "cpu",
    adjust: str | Path | None = None,
    sampling: Sampling = Sampling(),
) -> Served:
    """The server's policies: `checkpoint`, and with `adjust` the hybrid pair's adjustment policy
    (of the same task and step; ValueError otherwise); `sampling` replaces both checkpoints'
    sampling settings where it gives one (Policy.with_sampling)."""
    from factory.tasks import get_task
    from trainer.policy import load_policy

    path = Path(checkpoint)
    policy = load_policy(path, device).with_sampling(sampling)
    cfg, meta = policy.cfg, policy.meta
    scene = get_task(meta["task"]).scene
    joints = list(scene.joint_names())[: policy.action_dim]
    spaces = _spaces(policy)
    policies, all_spaces = {"main": policy}, {"main": spaces}
    adjust_md = None
    if adjust is not None:
        second = load_policy(Path(adjust), device).with_sampling(sampling)
        if (second.meta["task"], second.meta["dt"]) != (meta["task"], meta["dt"]):
            raise ValueError(
                f"--adjust-checkpoint: trained on {second.meta['task']} at {second.meta['dt']} s, "
                f"--checkpoint on {meta['task']} at {meta['dt']} s: a hybrid pair is of one task"
            )
        policies["adjust"], all_spaces["adjust"] = second, _spaces(second)
        adjust_md = AdjustMetadata(
            observation=_observation(second, joints),
            obs_horizon=second.cfg.obs_horizon,
            action_horizon=second.cfg.action_horizon,
            execute_horizon=second.cfg.execute,
            ensemble=second.cfg.ensemble,
            warm_start=second.cfg.warm_start,
            inference_steps=second.cfg.inference_steps,
            sampler=second.cfg.sampler,
            sampler_noise=second.cfg.sampler_noise,
            dataset_version=second.meta["dataset_version"],
            manifest_sha256=second.meta["manifest_sha256"],
            checkpoint_sha256=sha256_file(Path(adjust)),
            training_seed=int(second.meta["seed"]),
        )
    pose_names, pose_unit = POSE_NAMES[policy.features.name]
    md = Metadata(
        task=meta["task"],
        planner=meta.get("planner", ""),
        observation=_observation(policy, joints),
        goal=Space(shape=[policy.goal_dim], names=pose_names, unit=pose_unit.replace(" (yaw unwrapped)", "")),
        pose_layout=policy.features.name,
        adjust=adjust_md,
        action=Space(shape=[spaces.h_a, spaces.action_dim], names=joints, unit="rad (position commands)"),
        obs_horizon=spaces.h_o,
        action_horizon=spaces.h_a,
        execute_horizon=cfg.execute,
        ensemble=cfg.ensemble,
        warm_start=cfg.warm_start,
        data_identity_sha256=meta.get("data_identity_sha256"),
        step_seconds=float(meta["dt"]),
        inference_steps=cfg.inference_steps,
        sampler=cfg.sampler,
        sampler_noise=cfg.sampler_noise,
        max_batch=MAX_BATCH,
        dataset_version=meta["dataset_version"],
        manifest_sha256=meta["manifest_sha256"],
        checkpoint_sha256=sha256_file(path),
        code_version=meta.get("code_version", {}),
        training_seed=int(meta["seed"]),
        preset=cfg.preset,
        device=policy.device.type,
    )
    return Served(policies, all_spaces, md, threading.Lock())


def create_app(
    checkpoint: str | Path,
    host: str = "127.0.0.1",
    token: str | None = None,
    device: str | torch.device = "cpu",
    adjust: str | Path | None = None,
    sampling: Sampling = Sampling(),
) -> FastAPI:
    """The app for one checkpoint (or a hybrid pair with `adjust`, each sampled as `sampling`
    says where it says); refuses to build without a token when it will listen beyond
    loopback."""
    require_token = TokenGuard(host, token, TOKEN_ENV)
    served = load_served(checkpoint, device, adjust, sampling)
    app = FastAPI(title="contact-factory policy server", version="1")
    app.state.served = served
    # Counts body bytes as they arrive (chunked bodies too) and refuses NaN, Infinity and
    # overflowing numbers (a 400-digit integer would overflow numpy's float conversion) with a 422
    # naming the field, before the model or pydantic sees them (api/limits.py).
    app.state.max_body = max(max_act_body(sp) for sp in served.spaces.values())
    app.add_middleware(RequestLimits, max_body=app.state.max_body)

    @app.get("/healthz", response_model=Health)
    def healthz():
        return Health(status="ok", checkpoint_sha256=served.metadata.checkpoint_sha256)

    @app.get("/metadata", response_model=Metadata, dependencies=[Depends(require_token)])
    def metadata():
        return served.metadata

    @app.post(
        "/act",
        response_model=ActResponse,
        dependencies=[Depends(require_token)],
        responses={401: {"description": "bearer token required"}, 413: {"description": "body too large"}},
    )
    async def act(req: Annotated[ActRequest, Body()]):
        try:
            x = check_request(req.model_dump(exclude_none=True), served.spaces)
        except InputError as e:
            raise RequestValidationError(
                [{"loc": ("body", e.field), "msg": e.message, "type": "value_error", "input": None}]
            ) from None
        actions, seed, ms = await asyncio.to_thread(served.infer, x)
        out = actions if x.batched else actions[0]
        return ActResponse(
            actions=out.tolist(), seed=seed, inference_ms=round(ms, 3), step_seconds=served.metadata.step_seconds
        )

    @app.websocket("/ws")
    async def ws(websocket: WebSocket):
        if not require_token.ok(websocket.headers.get("authorization")):
            await websocket.close(code=1008, reason="missing or wrong bearer token")
            return
        await websocket.accept()
        await websocket.send_bytes(packb({"metadata": served.metadata.model_dump()}))
        try:
            while True:
                msg = await websocket.receive()
                if msg["type"] == "websocket.disconnect":
                    return
                data = msg.get("bytes")
                if data is None:
                    await websocket.send_bytes(
                        packb({"error": {"field": "frame", "message": "send binary msgpack frames"}})
                    )
                    continue
                if len(data) > MAX_FRAME:
                    await websocket.send_bytes(
                        packb({"error": {"field": "frame", "message": f"frame over {MAX_FRAME} bytes"}})
                    )
                    continue
                try:
                    x = check_request(unpackb(data), served.spaces)
                except CodecError as e:
                    await websocket.send_bytes(packb({"error": {"field": "frame", "message": str(e)}}))
                    continue
                except InputError as e:
                    await websocket.send_bytes(packb({"error": {"field": e.field, "message": e.message}}))
                    continue
                t0 = time.perf_counter()
                actions, seed, ms = await asyncio.to_thread(served.infer, x)
                await websocket.send_bytes(
                    packb(
                        {
                            "actions": actions if x.batched else actions[0],
                            "seed": seed,
                            "inference_ms": ms,
                            "server_ms": (time.perf_counter() - t0) * 1e3,
                            "step_seconds": served.metadata.step_seconds,
                        }
                    )
                )
        except WebSocketDisconnect:
            return

    return app
