"""The trainer: relabelled windows, normalisation, a tiny model that learns, exact resume, the CLI."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from trainer.config import preset
from trainer.data import Normalizer, WindowSampler, load_version
from trainer.train import Trainer, make_batch, diffusion_loss


@pytest.fixture(scope="module")
def episodes(tiny_dataset):
    store, version = tiny_dataset
    return load_version(store, version)


def test_goals_are_future_states_of_the_same_episode(episodes):
    ep, _, _ = episodes
    s = WindowSampler(ep, 3, 60)  # chunk goals only, as the paper relabels
    rng = np.random.default_rng(0)
    obs, act, goal, t = s.sample(rng, 2000)
    e = np.searchsorted(ep.ends, t, side="right")
    for i in range(len(t)):
        a, b = ep.starts[e[i]], ep.ends[e[i]]
        assert a <= t[i] < b
        future = ep.states[min(t[i] + 61, b - 1):b, :3]  # after the action window, same episode
        assert any(np.array_equal(goal[i], f) for f in future), i
        assert np.array_equal(obs[i, -1], ep.states[t[i]]) and np.array_equal(act[i, 0], ep.actions[t[i]])


def test_demo_goals_are_future_states_of_the_same_demo(episodes):
    ep, _, _ = episodes
    demo_of = np.searchsorted(np.unique(ep.demo_last), ep.demo_last)  # demo index per episode
    assert len(set(demo_of)) == 2 and ep.demo_last[-1] == ep.ends[-1] - 1
    s = WindowSampler(ep, 3, 60, demo_goal_fraction=1.0)
    obs, act, goal, t = s.sample(np.random.default_rng(0), 2000)
    e = np.searchsorted(ep.ends, t, side="right")
    beyond_chunk = 0
    for i in range(len(t)):
        first = ep.starts[demo_of == demo_of[e[i]]].min()
        assert first <= t[i] and np.array_equal(obs[i, -1], ep.states[t[i]])  # observations stay in the chunk
        future = ep.states[min(t[i] + 61, ep.demo_last[e[i]]):ep.demo_last[e[i]] + 1, :3]
        assert any(np.array_equal(goal[i], f) for f in future), i
        beyond_chunk += not any(np.array_equal(goal[i], f) for f in ep.states[t[i]:ep.ends[e[i]], :3])
    assert beyond_chunk > 1000  # most demo goals lie in later chunks


def test_windows_at_episode_edges_repeat_the_edge_frame(episodes):
    ep, _, _ = episodes
    s = WindowSampler(ep, 3, 60)
    rng = np.random.default_rng(1)
    # The first step of episode 1 (window index = its start) and the last step of episode 0.
    first = int(ep.starts[1])
    obs, act, goal, t = s.sample(rng, 1, np.array([first]))
    assert t[0] == first and np.array_equal(obs[0, 0], obs[0, 2]) and np.array_equal(obs[0, 0], ep.states[first])
    last = int(ep.ends[0]) - 1
    obs, act, goal, t = s.sample(rng, 1, np.array([last]))
    assert np.all(act[0] == ep.actions[last]) and np.array_equal(goal[0], ep.states[last, :3])


def test_normaliser_round_trip_and_range(episodes):
    ep, man, _ = episodes
    n = Normalizer.from_manifest(man)
    x = n.normalize("state", ep.states)
    assert x.min() >= -1 - 1e-5 and x.max() <= 1 + 1e-5
    assert np.allclose(n.unnormalize("state", x), ep.states, atol=1e-5)
    assert Normalizer.from_dict(json.loads(json.dumps(n.to_dict()))).to_dict() == n.to_dict()


def test_tiny_model_overfits_a_handful_of_windows(tiny_dataset, tmp_path):
    store, version = tiny_dataset
    cfg = preset("tiny", seed=0)
    tr = Trainer(store, version, cfg, tmp_path, {})
    rng = np.random.default_rng(0)
    idx = rng.integers(0, tr.train.num_windows, 8)
    batch = make_batch(tr.train, tr.norm, np.random.default_rng(0), 8, idx)
    opt = torch.optim.AdamW(tr.model.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)

    def loss_at(g_seed):
        with torch.no_grad():
            return float(diffusion_loss(tr.model, tr.ddpm, batch, torch.Generator().manual_seed(g_seed)))

    before = np.mean([loss_at(s) for s in range(5)])
    for _ in range(400):
        loss = diffusion_loss(tr.model, tr.ddpm, batch, gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = np.mean([loss_at(s) for s in range(5)])
    assert after < before / 5, (before, after)


def test_resume_continues_exactly(tiny_dataset, tmp_path):
    store, version = tiny_dataset
    cfg = preset("tiny", seed=4)
    a = Trainer(store, version, cfg, tmp_path / "a", {})
    for _ in range(3):
        a.train_step()
    path = a.save("latest.pt")
    losses_a = [a.train_step() for _ in range(3)]
    b = Trainer(store, version, cfg, tmp_path / "b", {})
    b.load(path)
    losses_b = [b.train_step() for _ in range(3)]
    assert losses_a == losses_b
    for pa, pb in zip(a.ema.model.parameters(), b.ema.model.parameters()):
        assert torch.equal(pa, pb)


def trainer_cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "trainer.cli", *args], capture_output=True, text=True, timeout=timeout)


def test_unknown_and_tampered_datasets_are_refused(tiny_dataset, tmp_path):
    store, version = tiny_dataset
    r = trainer_cli("--dataset", "v99", "--home", str(store.home), "--preset", "tiny")
    assert r.returncode == 2 and "v99 not found" in r.stderr
    home = tmp_path / "h"
    shutil.copytree(store.path(version), home / "datasets" / version)
    chunk = home / "datasets" / version / "data" / "action" / "c" / "0" / "0"
    chunk.chmod(0o644)
    data = bytearray(chunk.read_bytes())
    data[-1] ^= 0xFF
    chunk.write_bytes(bytes(data))
    r = trainer_cli("--dataset", version, "--home", str(home), "--preset", "tiny")
    assert r.returncode == 2 and "failed verification" in r.stderr and "sha256 mismatch" in r.stderr


def test_train_then_eval_from_the_command_line(tiny_dataset, tmp_path):
    store, version = tiny_dataset
    out = tmp_path / "run"
    r = trainer_cli("--dataset", version, "--home", str(store.home), "--preset", "tiny", "--out", str(out), "--seed", "1")
    assert r.returncode == 0, r.stderr
    best = r.stdout.strip().splitlines()[-1]
    assert best == str(out / "best.pt") and (out / "latest.pt").exists()
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert [rec["epoch"] for rec in log] == [1, 2]
    ck = torch.load(best, weights_only=True)
    assert ck["meta"]["dataset_version"] == version and ck["meta"]["manifest_sha256"] == store.manifest_sha256(version)
    assert ck["meta"]["seed"] == 1 and ck["config"]["preset"] == "tiny" and "code_version" in ck["meta"]
    r = trainer_cli("eval", "--checkpoint", best, "--episodes", "2", "--seed", "0", "--time-limit", "6", "--json")
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout.strip().splitlines()[-1])
    assert m["episodes"] == 2 and 0.0 <= m["success_rate"] <= 1.0
    for k in ("position_error_mean", "position_error_std", "orientation_error_mean", "orientation_error_std"):
        assert isinstance(m[k], float) and np.isfinite(m[k])
    # A second run into the same folder without --resume is refused; --resume continues.
    r = trainer_cli("--dataset", version, "--home", str(store.home), "--preset", "tiny", "--out", str(out))
    assert r.returncode == 2 and "--resume" in r.stderr
