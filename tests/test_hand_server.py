"""The policy server serving an AllegroHand hybrid pair: its pose layout, goals of the wrong size,
the adjustment policy on request, and the client's hybrid closed loop equal to `trainer eval`'s."""

import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from test_policy_server import run_cli, run_eval, start_server

from deploy.server import create_app


@pytest.fixture(scope="module")
def pair(hand_checkpoint):
    with TestClient(create_app(hand_checkpoint, adjust=hand_checkpoint)) as tc:
        yield tc


def _request(md, policy=None, goal_size=7):
    obs = np.zeros(md["observation"]["shape"], np.float32)
    obs[:, 3:7] = [0, 0, 0, 1]
    body = {"obs": obs.tolist(), "goal": [0.0] * (goal_size - 1) + [1.0], "seed": 0}
    if policy:
        body["policy"] = policy
    return body


def test_the_server_states_its_pose_layout_and_serves_the_pair(pair):
    md = pair.get("/metadata").json()
    assert md["pose_layout"] == "se3" and md["goal"]["shape"] == [7]
    assert md["goal"]["names"] == ["x", "y", "z", "qx", "qy", "qz", "qw"]
    assert md["observation"]["shape"] == [10, 7 + 16] and md["action_horizon"] == 40
    assert md["adjust"]["obs_horizon"] == 10 and md["adjust"]["checkpoint_sha256"] == md["checkpoint_sha256"]
    for policy in (None, "adjust"):
        r = pair.post("/act", json=_request(md, policy))
        assert r.status_code == 200, r.text
        assert np.array(r.json()["actions"]).shape == (40, 16)


def test_a_goal_of_the_wrong_size_gets_422_naming_the_field(pair, hand_checkpoint):
    md = pair.get("/metadata").json()
    r = pair.post("/act", json=_request(md, goal_size=3))  # an (x, y, yaw) goal sent to an SE(3) policy
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "goal"
    assert "shape must be [7]" in r.json()["detail"][0]["msg"]
    r = pair.post("/act", json={**_request(md), "policy": "other"})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "policy"
    with TestClient(create_app(hand_checkpoint)) as one:
        r = one.post("/act", json=_request(md, "adjust"))
        assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "policy"
        assert "serves one policy" in r.json()["detail"][0]["msg"]
        assert one.get("/metadata").json()["adjust"] is None


def test_the_client_runs_the_hybrid_pair_as_trainer_eval_does(hand_checkpoint):
    ck = str(hand_checkpoint)
    url, proc = start_server(ck, "--adjust-checkpoint", ck)
    try:
        common = ["--episodes", "2", "--seed", "4", "--time-limit", "3", "--settle-time", "0.2", "--json"]
        ev = run_eval("--checkpoint", ck, "--adjust-checkpoint", ck, *common)
        assert ev.returncode == 0, ev.stderr
        cl = run_cli("--sim", "allegro_hand_yaw", "--server", url.replace("http", "ws"), *common)
        assert cl.returncode == 0, cl.stderr
        m_ev, m_cl = json.loads(ev.stdout.splitlines()[-1]), json.loads(cl.stdout.splitlines()[-1])
        keys = ["episodes", "success_rate", "position_error_mean", "orientation_error_mean", "switched", "dropped"]
        assert {k: m_cl[k] for k in keys} == {k: m_ev[k] for k in keys}
        assert m_cl["task"] == m_ev["task"] == "allegro_hand_yaw"
        assert m_cl["hybrid"] == m_ev["hybrid"] == {"tolerance": 0.3, "settle_time": 0.2, "open_time": 1.0}
        # the client is torch-free: hybrid options on a single-policy server are refused by it too
        r = run_cli("--sim", "iiwa_bimanual", "--server", url, "--open-time", "1")
        assert r.returncode == 2
    finally:
        proc.terminate()
        proc.wait(30)
