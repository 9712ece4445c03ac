"""The policy server on loopback with a tiny checkpoint: metadata, chunks, bad input, tokens, and
closed-loop metrics through the client equal to `trainer eval`'s."""

import json
import os
import socket
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest
import torch

from deploy.client import PolicyServerError, connect
from deploy.codec import packb, unpackb
from factory.data.store import sha256_file
from trainer.policy import Sampling, load_policy

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}  # the same single-thread arithmetic in every process


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(checkpoint, *extra) -> tuple[str, subprocess.Popen]:
    """A policy-server process on a free loopback port, once it answers /healthz: (url, process)."""
    port = free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "--checkpoint",
            str(checkpoint),
            "--port",
            str(port),
            "--threads",
            "1",
            *extra,
        ],
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.time() + 120
    while time.time() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"policy-server exited: {proc.stdout.read() if proc.stdout else ''}")
        try:
            if httpx.get(url + "/healthz", timeout=2).status_code == 200:
                break
        except httpx.TransportError:
            time.sleep(0.5)
    else:
        proc.kill()
        raise RuntimeError("policy-server did not start")
    return url, proc


@pytest.fixture(scope="module")
def server(tiny_checkpoint):
    url, proc = start_server(tiny_checkpoint)
    yield url
    proc.terminate()
    proc.wait(30)


def obs_goal(batch=None):
    rng = np.random.default_rng(0)
    shape = (3, 9) if batch is None else (batch, 3, 9)
    obs = (rng.normal(0, 0.3, shape) + np.r_[0.65, 0, 0, [0] * 6]).astype(np.float32)
    goal = np.array([0.65, 0.0, np.pi], np.float32)
    return obs, goal if batch is None else np.tile(goal, (batch, 1))


def test_metadata_matches_the_checkpoint(server, tiny_checkpoint):
    ck = torch.load(tiny_checkpoint, weights_only=True)
    md = httpx.get(server + "/metadata").json()
    assert md["checkpoint_sha256"] == sha256_file(tiny_checkpoint)
    assert md["dataset_version"] == ck["meta"]["dataset_version"]
    assert md["manifest_sha256"] == ck["meta"]["manifest_sha256"]
    # The policy traces back to the exact generation settings of its data.
    assert md["data_identity_sha256"] == ck["meta"]["data_identity_sha256"] and len(md["data_identity_sha256"]) == 64
    assert md["code_version"] == ck["meta"]["code_version"] and md["training_seed"] == 2
    assert (md["obs_horizon"], md["action_horizon"]) == (ck["config"]["obs_horizon"], ck["config"]["action_horizon"])
    assert md["observation"]["shape"] == [3, 9] and md["action"]["shape"] == [60, 6] and md["goal"]["shape"] == [3]
    assert md["step_seconds"] == ck["meta"]["dt"] and md["task"] == "iiwa_bimanual"
    with connect(server, transport="ws") as c:  # the WebSocket sends the same metadata on connect
        assert c.metadata == md


def test_chunks_have_the_right_shape_and_are_deterministic(server, tiny_checkpoint):
    obs, goal = obs_goal()
    with connect(server, transport="ws") as ws, connect(server, transport="rest") as rest:
        a, info = ws.act(obs, goal, seed=7)
        assert a.shape == (60, 6) and a.dtype == np.float32 and info["seed"] == 7 and info["inference_ms"] > 0
        assert np.array_equal(ws.act(obs, goal, seed=7)[0], a)
        assert np.array_equal(rest.act(obs, goal, seed=7)[0], a)  # REST and WebSocket agree
        assert not np.array_equal(ws.act(obs, goal, seed=8)[0], a)
        b, _ = ws.act(*obs_goal(4), seed=7)
        assert b.shape == (4, 60, 6)
        _, info = ws.act(obs, goal)  # no seed: the server draws one and says which
        assert np.array_equal(ws.act(obs, goal, seed=info["seed"])[0], ws.act(obs, goal, seed=info["seed"])[0])
        # The served chunk is the local policy's, bit for bit.
        torch.set_num_threads(1)
        local = load_policy(tiny_checkpoint).act(obs[None], goal[None], torch.Generator().manual_seed(7))[0]
        assert np.array_equal(local, a)
        # Warm start: the server denoises from the given chunk, as the local policy does.
        w, _ = ws.act(obs, goal, seed=7, init=a)
        assert np.array_equal(
            w, load_policy(tiny_checkpoint).act(obs[None], goal[None], torch.Generator().manual_seed(7), a[None])[0]
        )
        assert not np.array_equal(w, a)


GOOD = {"obs": [[0.6] + [0.0] * 8] * 3, "goal": [0.65, 0.0, 3.14]}
BAD_JSON = [
    ({"goal": GOOD["goal"]}, "obs"),
    ({"obs": GOOD["obs"]}, "goal"),
    ({**GOOD, "obs": [[0.0] * 9] * 2}, "obs"),  # h_o wrong
    ({**GOOD, "obs": [[0.0] * 8] * 3}, "obs"),  # state dimension wrong
    ({**GOOD, "obs": [[0.0] * 9, [0.0] * 9, [0.0] * 8]}, "obs"),  # ragged
    ({**GOOD, "obs": [["a"] * 9] * 3}, "obs"),  # wrong type
    ({**GOOD, "obs": [[True] * 9] * 3}, "obs"),
    ({**GOOD, "goal": [0.65, 0.0]}, "goal"),
    ({**GOOD, "goal": [[0.65, 0.0, 3.14]] * 2}, "goal"),  # batched goal, single obs
    ({**GOOD, "obs": [[[0.0] * 9] * 3] * 300, "goal": [[0.0] * 3] * 300}, "obs"),  # batch too large
    ({**GOOD, "seed": -1}, "seed"),
    ({**GOOD, "seed": "x"}, "seed"),
    ({**GOOD, "init": [[0.0] * 6] * 59}, "init"),
    ({**GOOD, "extra": 1}, "extra"),
]


@pytest.mark.parametrize("body,field", BAD_JSON)
def test_bad_json_gets_422_naming_the_field(server, body, field):
    r = httpx.post(server + "/act", json=body)
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"][-1] == field


def test_nan_inf_and_malformed_bodies(server):
    for bad in (b"NaN", b"Infinity", b"-Infinity", b"1e999"):
        obs = "[[" + ",".join([bad.decode()] + ["0"] * 8) + "]" + ",[0,0,0,0,0,0,0,0,0]" * 2 + "]"
        r = httpx.post(
            server + "/act", content=f'{{"obs": {obs}, "goal": [0,0,0]}}', headers={"content-type": "application/json"}
        )
        assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "obs", r.text
    r = httpx.post(server + "/act", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert httpx.post(server + "/act", json=GOOD).status_code == 200  # still serving


def test_bad_websocket_frames_get_error_frames_and_the_connection_stays(server):
    obs, goal = obs_goal()
    bad = [
        ({"obs": obs[:2], "goal": goal}, "obs"),
        ({"obs": np.where(np.eye(3, 9) > 0, np.nan, obs), "goal": goal}, "obs"),
        ({"obs": np.full((3, 9), np.inf, np.float32), "goal": goal}, "obs"),
        ({"obs": obs.astype(np.int32), "goal": goal}, "obs"),
        ({"obs": obs}, "goal"),
        ({"obs": obs, "goal": goal.astype(np.float16)[:2]}, "goal"),
        ({"obs": obs, "goal": goal, "init": np.zeros((60, 5), np.float32)}, "init"),
        ({"obs": obs, "goal": goal, "seed": 2**64 - 1}, "seed"),
        ([1, 2, 3], "body"),
    ]
    with connect(server, transport="ws") as c:
        for req, field in bad:
            c._ws.send(packb(req))
            reply = unpackb(c._ws.recv(timeout=30))
            assert reply["error"]["field"] == field, (req, reply)
        for raw in (
            b"\xc1garbage",
            packb({"obs": {"__ndarray__": True, "dtype": "<f4", "shape": [3, 9], "data": b"xx"}}),
            packb({"obs": {"__ndarray__": True, "dtype": "|O", "shape": [1], "data": b"x" * 8}}),
        ):
            c._ws.send(raw)
            assert unpackb(c._ws.recv(timeout=30))["error"]["field"] == "frame"
        c._ws.send("text, not binary")
        assert unpackb(c._ws.recv(timeout=30))["error"]["field"] == "frame"
        with pytest.raises(PolicyServerError, match="obs"):
            c.act(obs[:1], goal)
        assert c.act(obs, goal, seed=1)[0].shape == (60, 6)  # same connection, still serving


def test_token_required_beyond_loopback(tiny_checkpoint, monkeypatch):
    from fastapi.testclient import TestClient

    from deploy.server import create_app

    monkeypatch.delenv("POLICY_SERVER_TOKEN", raising=False)
    with pytest.raises(RuntimeError, match="token"):
        create_app(tiny_checkpoint, host="0.0.0.0")
    app = create_app(tiny_checkpoint, host="0.0.0.0", token="s3cret")
    with TestClient(app) as tc:
        assert tc.get("/healthz").status_code == 200
        assert tc.get("/metadata").status_code == 401
        assert tc.post("/act", json=GOOD).status_code == 401
        assert tc.post("/act", json=GOOD, headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert tc.post("/act", json=GOOD, headers={"Authorization": "Bearer s3cret"}).status_code == 200
        from starlette.websockets import WebSocketDisconnect

        with pytest.raises(WebSocketDisconnect):
            with tc.websocket_connect("/ws") as ws:
                ws.receive_bytes()
        with tc.websocket_connect("/ws", headers={"Authorization": "Bearer s3cret"}) as ws:
            assert "metadata" in unpackb(ws.receive_bytes())


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-c", "import sys; from deploy.cli import client_main; sys.exit(client_main())", *args],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=600,
    )


def run_eval(*args):
    """`trainer eval` in a subprocess with the same thread settings as the server."""
    return subprocess.run(
        [sys.executable, "-m", "trainer.cli", "eval", *args], capture_output=True, text=True, env=ENV, timeout=600
    )


def test_client_closed_loop_metrics_equal_trainer_eval(server, tiny_checkpoint):
    common = ["--episodes", "3", "--seed", "5", "--time-limit", "12", "--json"]
    ev = run_eval("--checkpoint", str(tiny_checkpoint), *common)
    assert ev.returncode == 0, ev.stderr
    cl = run_cli("--sim", "iiwa_bimanual", "--server", server.replace("http", "ws"), *common)
    assert cl.returncode == 0, cl.stderr
    m_ev, m_cl = json.loads(ev.stdout.splitlines()[-1]), json.loads(cl.stdout.splitlines()[-1])
    keys = [
        "episodes",
        "success_rate",
        "position_error_mean",
        "position_error_std",
        "orientation_error_mean",
        "orientation_error_std",
        "yaw_sign_changes_mean",
        "duration_s_mean",
    ]
    assert {k: m_cl[k] for k in keys} == {k: m_ev[k] for k in keys}
    assert m_cl["episodes"] == 3 and np.isfinite(m_cl["position_error_mean"])
    # REST gives the same episodes, with a warm start too (the two paths share one rollout loop).
    warm = ["--execute", "30", "--warm-start"]
    ev_w = run_eval("--checkpoint", str(tiny_checkpoint), *common, *warm)
    cl_w = run_cli("--sim", "iiwa_bimanual", "--server", server, "--transport", "rest", *common, *warm)
    assert ev_w.returncode == 0 and cl_w.returncode == 0, (ev_w.stderr, cl_w.stderr)
    m_ev, m_cl = json.loads(ev_w.stdout.splitlines()[-1]), json.loads(cl_w.stdout.splitlines()[-1])
    assert {k: m_cl[k] for k in keys} == {k: m_ev[k] for k in keys}


def test_client_bad_arguments_exit_2(server):
    r = run_cli("--sim", "allegro_hand", "--server", server, "--episodes", "1")
    assert r.returncode == 2 and "--sim" in r.stderr
    r = run_cli("--sim", "iiwa_bimanual", "--server", "ws://127.0.0.1:1", "--episodes", "1")
    assert r.returncode == 2 and "cannot connect" in r.stderr
    r = run_cli("--sim", "iiwa_bimanual", "--server", server, "--episodes", "0")
    assert r.returncode == 2 and "--episodes" in r.stderr
    r = run_cli("--sim", "iiwa_bimanual", "--server", server, "--execute", "61")
    assert r.returncode == 2 and "--execute" in r.stderr


def test_fewer_inference_steps_are_served_and_evaluated_alike(tiny_checkpoint):
    """--inference-steps: the policy samples with that many strided steps (another chunk for the
    same seed), the server states it, and the client's episodes equal trainer eval's."""
    policy = load_policy(tiny_checkpoint)
    obs, goal = obs_goal(batch=2)
    fast = policy.with_sampling(Sampling(inference_steps=3))
    assert fast.cfg.inference_steps == 3 and policy.cfg.inference_steps != 3
    a = policy.act(obs, goal, torch.Generator().manual_seed(1))
    b = fast.act(obs, goal, torch.Generator().manual_seed(1))
    assert a.shape == b.shape and not np.allclose(a, b)
    url, proc = start_server(tiny_checkpoint, "--inference-steps", "3")
    try:
        assert httpx.get(url + "/metadata").json()["inference_steps"] == 3
        common = ["--episodes", "2", "--seed", "5", "--time-limit", "6", "--json"]
        ev = run_eval("--checkpoint", str(tiny_checkpoint), "--inference-steps", "3", *common)
        cl = run_cli("--sim", "iiwa_bimanual", "--server", url.replace("http", "ws"), *common)
        assert ev.returncode == 0 and cl.returncode == 0, (ev.stderr, cl.stderr)
        m_ev, m_cl = json.loads(ev.stdout.splitlines()[-1]), json.loads(cl.stdout.splitlines()[-1])
        assert m_ev["inference_steps"] == m_cl["inference_steps"] == 3
        keys = ["success_rate", "position_error_mean", "orientation_error_mean", "duration_s_mean"]
        assert {k: m_cl[k] for k in keys} == {k: m_ev[k] for k in keys}
    finally:
        proc.terminate()
        proc.wait(30)
    for bad in ("0", str(policy.cfg.train_steps + 1)):
        r = run_eval("--checkpoint", str(tiny_checkpoint), "--inference-steps", bad, "--episodes", "1")
        assert r.returncode == 2 and "--inference-steps" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "--checkpoint", str(tiny_checkpoint), "--inference-steps", "0"],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=120,
    )
    assert r.returncode == 2 and "--inference-steps" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_the_deterministic_sampler_is_served_and_its_seed_changes_nothing(tiny_checkpoint):
    """--sampler ddim --noise fixed: every chunk starts from one draw and no step adds noise, so a
    request gets the same chunk whatever its seed (the fresh-noise sampler does not); the server
    states the sampler; a sampler it does not know is one line and exit 2."""
    policy = load_policy(tiny_checkpoint)
    obs, goal = obs_goal(batch=2)
    det = policy.with_sampling(Sampling(sampler="ddim", sampler_noise="fixed"))
    chunk = det.with_sampling(Sampling(sampler_noise="chunk"))
    a, b = (det.act(obs, goal, torch.Generator().manual_seed(s)) for s in (1, 2))
    assert np.array_equal(a, b) and np.isfinite(a).all()
    c, d = (chunk.act(obs, goal, torch.Generator().manual_seed(s)) for s in (1, 2))
    assert not np.allclose(c, d)
    url, proc = start_server(tiny_checkpoint, "--sampler", "ddim", "--noise", "fixed")
    try:
        md = httpx.get(url + "/metadata").json()
        assert (md["sampler"], md["sampler_noise"]) == ("ddim", "fixed")
        body = {"obs": obs[0].tolist(), "goal": goal[0].tolist()}
        r1, r2 = (httpx.post(url + "/act", json={**body, "seed": s}).json() for s in (1, 2))
        assert r1["actions"] == r2["actions"]
        assert np.allclose(r1["actions"], a[0], atol=1e-5)
    finally:
        proc.terminate()
        proc.wait(30)
    for flag, bad in (("--sampler", "euler"), ("--noise", "none")):
        r = run_eval("--checkpoint", str(tiny_checkpoint), flag, bad, "--episodes", "1")
        assert r.returncode == 2 and r.stderr.strip().startswith(f"trainer eval: error: {flag}: "), r.stderr
        assert len(r.stderr.strip().splitlines()) == 1


def test_a_policys_closed_loop_settings_are_the_default_and_can_be_overridden(tiny_dataset, tmp_path):
    """A config's ensemble weight and warm start (the cpu-hour preset's way of running) are what
    `trainer eval` and the server's metadata use without flags; flags override them; a full-chunk
    execute turns both off instead of failing; a config that asks for them without overlapping
    chunks is refused."""
    from deploy.server import load_served
    from trainer.config import preset
    from trainer.errors import BadTrainConfig
    from trainer.train import Trainer

    store, version = tiny_dataset
    cfg = preset("tiny", epochs=1, execute_horizon=30, ensemble=0.5, warm_start=True)
    Trainer(store, version, cfg, tmp_path / "run", {"code_version": {"git_commit": "test"}}).run()
    ck = str(tmp_path / "run" / "latest.pt")
    md = load_served(ck).metadata
    assert (md.ensemble, md.warm_start, md.execute_horizon) == (0.5, True, 30)
    common = ["--checkpoint", ck, "--episodes", "1", "--time-limit", "2", "--json"]
    for flags, want in (
        ((), (0.5, True)),
        (("--ensemble", "0", "--no-warm-start"), (0.0, False)),
        (("--execute", "60"), (0.0, False)),
    ):
        r = run_eval(*common, *flags)
        assert r.returncode == 0, r.stderr
        m = json.loads(r.stdout.strip().splitlines()[-1])
        assert (m["ensemble"], m["warm_start"]) == want, (flags, m)
    for bad in ({"ensemble": 0.5}, {"warm_start": True}):
        with pytest.raises(BadTrainConfig, match="must be below action_horizon"):
            preset("tiny", **bad)
