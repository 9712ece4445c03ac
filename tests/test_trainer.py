"""The trainer: relabelled windows, normalisation, a tiny model that learns, exact resume, the CLI."""

import io
import json
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from shared_artefacts import copy_version

from trainer.config import preset
from trainer.data import Episodes, Normalizer, RunTolerance, WindowSampler, load_version, split_demos
from trainer.train import Trainer, diffusion_loss, make_batch


@pytest.fixture(scope="module")
def episodes(tiny_dataset):
    store, version = tiny_dataset
    return load_version(store, version)


def synthetic_episodes(jump_at: int = 4) -> Episodes:
    """Two demos of three 80-step chunks each; every chunk starts where the previous one ended,
    to within 1 mm, except chunk `jump_at`, which the execution reset 5 cm away (not a continuation)."""
    rng = np.random.default_rng(0)
    states, demo, ends, t = [], [], [], 0
    for d in range(2):
        x = np.zeros(9, np.float32)
        for c in range(3):
            x = x + np.float32(0.05 if 3 * d + c == jump_at else 0.001)  # a reset moves a little or a lot
            steps = np.cumsum(rng.normal(0, 0.001, (80, 9)), axis=0).astype(np.float32)
            chunk = x + steps - steps[0]
            states.append(chunk)
            x = chunk[-1]
            t += 80
            ends.append(t)
            demo.append(d)
    s = np.concatenate(states)
    e = np.array(ends, np.int64)
    return Episodes(s, s[:, 3:] + 0.001, np.concatenate([[0], e[:-1]]), e, np.array(demo, np.int64))


def test_runs_join_continuing_chunks_and_never_cross_a_reset_or_a_demo():
    ep = synthetic_episodes(jump_at=4)  # demo 1's second chunk starts after a reset
    starts, ends = ep.runs()
    assert starts.tolist() == [0, 240, 320] and ends.tolist() == [240, 320, 480]
    assert [len(r) for r in (Episodes(ep.states, ep.actions, ep.starts, ep.ends).runs()[0],)] == [
        6
    ]  # no demo ids: no joins
    assert ep.runs(RunTolerance(0.0, 0.0, 0.0))[0].tolist() == ep.starts.tolist()  # zero tolerance: every chunk alone


def test_goals_lie_after_the_action_window_in_the_same_run():
    ep = synthetic_episodes(jump_at=4)
    h_o, h_a = 3, 20
    s = WindowSampler(ep, h_o, h_a)
    runs = list(zip(*ep.runs()))
    obs, act, goal, t = s.sample(np.random.default_rng(0), 3000)
    beyond_chunk = 0
    for i in range(len(t)):
        a, b = next((a, b) for a, b in runs if a <= t[i] < b)
        assert t[i] + h_a + 1 < b  # the actions and at least one goal step fit: no padding
        assert np.array_equal(act[i], ep.actions[t[i] : t[i] + h_a])
        assert np.array_equal(obs[i], ep.states[np.maximum(np.arange(t[i] - h_o + 1, t[i] + 1), a)])
        match = [j for j in range(t[i] + h_a + 1, b) if np.array_equal(goal[i], ep.states[j, :3])]
        assert match, i  # a state after the action window, in the same run (so never across a reset)
        chunk_end = ep.ends[np.searchsorted(ep.ends, t[i], side="right")]
        beyond_chunk += match[0] >= chunk_end
    assert beyond_chunk > 1000  # continuing chunks relabel across their boundary
    # Every step that can hold a window is drawn: the windows of run [a, b) are a .. b - h_a - 2.
    assert s.num_windows == sum(b - a - h_a - 1 for a, b in runs)


def test_validation_demos_are_not_training_demos():
    ep = synthetic_episodes()
    train, val = split_demos(ep, 0.5, seed=0)
    assert set(train.demo) | set(val.demo) == {0, 1} and not set(train.demo) & set(val.demo)
    assert len(train.ends) == len(val.ends) == 3


def test_dataset_windows_have_no_hold_padding(episodes):
    ep, _, _ = episodes
    s = WindowSampler(ep, 3, 60)
    assert s.num_windows > 0
    starts, ends = ep.runs()
    assert len(starts) < ep.num_episodes  # the greedy demo's chunks continue one another
    obs, act, goal, t = s.sample(np.random.default_rng(1), 500)
    assert all(np.array_equal(act[i], ep.actions[t[i] : t[i] + 60]) for i in range(len(t)))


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


def _weights(path) -> dict:
    ck = torch.load(path, weights_only=True)
    state = {f"model.{k}": v for k, v in ck["model"].items()}
    state.update({f"ema.{k}": v for k, v in ck["ema"].items()})
    for i, st in ck["optimizer"]["state"].items():
        state.update({f"opt.{i}.{k}": v for k, v in st.items() if isinstance(v, torch.Tensor)})
    return {"step": ck["step"], "epoch": ck["epoch"], "state": state}


def _same_weights(a: dict, b: dict) -> bool:
    return (
        (a["step"], a["epoch"]) == (b["step"], b["epoch"])
        and a["state"].keys() == b["state"].keys()
        and all(torch.equal(a["state"][k], b["state"][k]) for k in a["state"])
    )


class _Stop(Exception):
    pass


def test_a_run_stopped_anywhere_resumes_to_the_uninterrupted_result(tiny_dataset, tmp_path):
    """Stopped in the middle of its second epoch (what Ctrl-C or a killed machine does: the last
    latest.pt is the first epoch's), the run resumed from latest.pt ends with the same weights,
    EMA and optimiser state, to the bit, as the run that was never stopped."""
    store, version = tiny_dataset
    cfg = preset("tiny", seed=5, epochs=3)
    whole = Trainer(store, version, cfg, tmp_path / "whole", {})
    whole.run()

    def stop_at(step):
        def progress(t, loss):
            if t.step == step:
                raise _Stop

        return progress

    cut = Trainer(store, version, cfg, tmp_path / "cut", {})
    with pytest.raises(_Stop):
        cut.run(stop_at(cut.steps_per_epoch + 3))
    for stop in (2 * cut.steps_per_epoch + 5, None):  # stopped twice, the second time in epoch 3
        again = Trainer(store, version, cfg, tmp_path / "cut", {})
        again.load(tmp_path / "cut" / "latest.pt")
        if stop is None:
            again.run()
        else:
            with pytest.raises(_Stop):
                again.run(stop_at(stop))
    assert _same_weights(_weights(tmp_path / "whole" / "latest.pt"), _weights(tmp_path / "cut" / "latest.pt"))


def test_a_constant_schedule_run_extends_to_the_longer_runs_result(tiny_dataset, tmp_path):
    """Under lr_schedule "constant" a finished 2-epoch run resumed with 3 epochs ends where a
    3-epoch run does (the cosine schedule refuses: its rate depends on the length)."""
    from trainer.errors import CheckpointRefused

    store, version = tiny_dataset
    cfg = preset("tiny", seed=6, epochs=3, lr_schedule="constant", action_error_every=5)
    Trainer(store, version, cfg, tmp_path / "long", {}).run()
    short = Trainer(store, version, replace(cfg, epochs=2), tmp_path / "short", {})
    short.run()
    longer = Trainer(store, version, cfg, tmp_path / "short", {})
    longer.load(tmp_path / "short" / "latest.pt")
    longer.run()
    assert _same_weights(_weights(tmp_path / "long" / "latest.pt"), _weights(tmp_path / "short" / "latest.pt"))
    with pytest.raises(CheckpointRefused, match="an extension needs --epochs of at least 3"):
        Trainer(store, version, replace(cfg, epochs=2), tmp_path / "x", {}).load(tmp_path / "long" / "latest.pt")
    cosine = replace(cfg, lr_schedule="cosine")
    Trainer(store, version, replace(cosine, epochs=2), tmp_path / "cos", {}).run()
    with pytest.raises(CheckpointRefused, match="epochs is 2 in its checkpoint, 3 here"):
        Trainer(store, version, cosine, tmp_path / "cos2", {}).load(tmp_path / "cos" / "latest.pt")


def test_the_gpu_paths_loader_workers_and_bf16_run_on_cpu(tiny_dataset, tmp_path):
    """The path a CUDA run takes (batches prepared by loader worker processes, the network under
    bf16 autocast) on the CPU: the workers' batches are the in-process ones, to the bit, and a
    bf16 run trains (finite, falling loss) and records that it was bf16."""
    store, version = tiny_dataset
    cfg = preset("tiny", seed=8, epochs=2)
    plain = Trainer(store, version, cfg, tmp_path / "plain", {})
    plain.run()
    ahead = Trainer(store, version, cfg, tmp_path / "ahead", {}, loader_workers=2)
    ahead.run()
    assert _same_weights(_weights(tmp_path / "plain" / "latest.pt"), _weights(tmp_path / "ahead" / "latest.pt"))
    half = Trainer(store, version, cfg, tmp_path / "bf16", {}, loader_workers=2, bf16=True)
    dtypes = set()
    half.model.out.register_forward_hook(lambda m, i, o: dtypes.add(o.dtype))
    log = io.StringIO()
    half.run(log=log)
    assert dtypes == {torch.bfloat16}  # the network ran under autocast
    losses = [json.loads(x)["loss"] for x in log.getvalue().splitlines()]
    assert np.isfinite(losses).all() and losses[-1] < losses[0], losses
    ck = torch.load(tmp_path / "bf16" / "latest.pt", weights_only=True)
    assert ck["meta"]["bf16"] is True and ck["step"] == 2 * half.steps_per_epoch
    assert all(v.dtype == torch.float32 for v in ck["model"].values() if v.is_floating_point())
    # the same batches and noise, other arithmetic: other weights
    assert not _same_weights(_weights(tmp_path / "plain" / "latest.pt"), _weights(tmp_path / "bf16" / "latest.pt"))


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ("--action-horizon", "30"),
            "--action-horizon: action_horizon must be a positive multiple of 4 (the U-Net of 3 levels halves it "
            "2 times), got 30",
        ),
        (("--execute-horizon", "40"), "--execute-horizon: execute_horizon must be in [1, action_horizon=32], got 40"),
        (
            ("--action-horizon", "16", "--execute-horizon", "24"),
            "--execute-horizon: execute_horizon must be in [1, action_horizon=16], got 24",
        ),
        (("--lr-schedule", "step"), "--lr-schedule: lr_schedule must be one of cosine, constant, got 'step'"),
        (("--batch-size", "0"), "--batch-size: batch_size must be at least 1, got 0"),
        (("--down-dims", "48,x"), "--down-dims: down_dims must be comma-separated widths, got '48,x'"),
        (
            ("--down-dims", "48,90,192"),
            "--down-dims: ModelConfig.down_dims (48, 90, 192) must be multiples of n_groups 8",
        ),
    ],
)
def test_a_recipe_that_cannot_work_is_refused_naming_the_flag(tiny_dataset, args, message, tmp_path, capsys):
    from trainer.cli import main

    store, version = tiny_dataset
    out = tmp_path / "run"
    try:
        rc = main(["--dataset", version, "--home", str(store.home), "--preset", "cpu", "--out", str(out), *args])
    except SystemExit as e:  # refused by the parser, before the dataset is read
        rc = e.code
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err == f"trainer: error: {message}", err
    assert not out.exists()


def test_a_full_chunk_execute_turns_the_closed_loop_blend_off():
    """cpu-hour blends and warm-starts overlapping chunks; asked to execute whole chunks, its
    config drops both rather than refusing (as trainer eval does)."""
    from argparse import Namespace

    from trainer.cli import _OVERRIDES, _field, with_overrides

    args = Namespace(**{_field(f): None for f, _, _ in _OVERRIDES})
    args.execute_horizon = 16
    cfg = with_overrides(preset("cpu-hour"), args)
    assert (cfg.execute, cfg.action_horizon, cfg.ensemble, cfg.warm_start) == (16, 16, 0.0, False)
    assert with_overrides(preset("cpu-hour"), args, horizons=False) == preset("cpu-hour")


def trainer_cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "trainer.cli", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def paused_run(tiny_dataset, tmp_path_factory):
    """A tiny two-epoch run (seed 7) stopped after its first epoch: (run folder, common CLI args)."""
    store, version = tiny_dataset
    run = tmp_path_factory.mktemp("paused") / "run"
    tr = Trainer(store, version, preset("tiny", seed=7, epochs=2), run, {"code_version": {"git_commit": "test"}})
    for _ in range(tr.steps_per_epoch):
        tr.train_step()
    tr.epoch = 1  # where run() writes latest.pt
    tr.save("latest.pt")
    common = ["--dataset", version, "--home", str(store.home), "--out", str(run), "--resume", "--threads", "1"]
    return run, common


@pytest.mark.parametrize(
    "change, message",
    [
        (("--epochs", "3"), "epochs is 2 in its checkpoint, 3 here (resume it with --epochs 2)"),
        (("--seed", "8"), "seed is 7 in its checkpoint, 8 here (resume it with --seed 7)"),
        (("--preset", "cpu"), "preset is tiny in its checkpoint, cpu here (resume it with --preset tiny)"),
        (
            ("--windows-per-epoch", "512"),
            "windows_per_epoch is 256 in its checkpoint, 512 here (resume it with --windows-per-epoch 256)",
        ),
        (("--delta-power", "0.5"), "delta_power is 1.0 in its checkpoint, 0.5 here (resume it with --delta-power 1.0)"),
    ],
)
def test_resume_with_another_training_config_is_refused(paused_run, change, message, capsys):
    # Another epochs would stretch the cosine schedule mid-run, another seed redraw the demo split
    # (validation demos trained on), another preset build another network: exit 2, one line.
    from trainer.cli import main

    run, common = paused_run
    same = {"--preset": "tiny", "--epochs": "2", "--seed": "7"}
    before = (run / "latest.pt").read_bytes()
    rc = main([*common, *[x for k, v in {**same, change[0]: change[1]}.items() for x in (k, v)]])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err == f"trainer: error: cannot resume run {run}: {message}"
    assert (run / "latest.pt").read_bytes() == before and not (run / "train_log.jsonl").exists()


def test_resume_with_the_same_config_continues(paused_run, tmp_path, capsys):
    from trainer.cli import main

    run, common = paused_run
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    common = [copy.as_posix() if a == str(run) else a for a in common]
    assert main([*common, "--preset", "tiny", "--epochs", "2", "--seed", "7"]) == 0, capsys.readouterr().err
    ck = torch.load(copy / "latest.pt", weights_only=True)
    assert (ck["epoch"], ck["step"]) == (2, 16)  # the second epoch's 8 steps
    assert [json.loads(x)["epoch"] for x in (copy / "train_log.jsonl").read_text().splitlines()] == [2]


def test_resume_compares_the_dataset_and_every_config_field(paused_run, tiny_dataset):
    from dataclasses import replace

    from trainer.errors import CheckpointRefused
    from trainer.resume import resume_refusal

    store, version = tiny_dataset
    run, _ = paused_run
    ck = torch.load(run / "latest.pt", weights_only=True)
    cfg, sha = preset("tiny", seed=7, epochs=2), store.manifest_sha256(version)
    assert resume_refusal(ck, cfg, version, sha, 1) is None
    assert resume_refusal(ck, cfg, "v9", sha, 1) == (
        f"dataset_version is {version} in its checkpoint, v9 here (resume it with --dataset {version})"
    )
    assert resume_refusal(ck, cfg, version, "0" * 64, 1) == (
        f"manifest_sha256 is {sha[:12]} in its checkpoint, 000000000000 here"
    )
    assert (
        resume_refusal(ck, cfg, version, sha, 2)
        == "workers is 1 in its checkpoint, 2 here (resume it with --workers 1)"
    )
    assert resume_refusal(ck, replace(cfg, val_fraction=0.5), version, sha, 1).startswith("val_fraction is 0.05 ")
    assert resume_refusal(ck, replace(cfg, model=replace(cfg.model, cond_dim=32)), version, sha, 1).startswith(
        "model.cond_dim is 16 in its checkpoint, 32 here"
    )
    assert resume_refusal({**ck, "format": 2}, cfg, version, sha, 1).startswith("format is 2 in its checkpoint, 3 here")
    # The library path refuses too (trainer/distributed.py's workers load through it).
    tr = Trainer(store, version, preset("tiny", seed=8, epochs=2), run.parent / "other", {})
    with pytest.raises(CheckpointRefused, match="seed is 7 in its checkpoint, 8 here"):
        tr.load(run / "latest.pt")


def test_unknown_and_tampered_datasets_are_refused(tiny_dataset, tmp_path):
    store, version = tiny_dataset
    r = trainer_cli("--dataset", "v99", "--home", str(store.home), "--preset", "tiny")
    assert r.returncode == 2 and "v99 not found" in r.stderr
    home = copy_version(store, version, tmp_path / "h").home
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
    r = trainer_cli(
        "--dataset", version, "--home", str(store.home), "--preset", "tiny", "--out", str(out), "--seed", "1"
    )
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


def test_warm_start_continues_the_chunk_and_needs_an_unexecuted_rest():
    from factory.sim.evaluation import EvalConfig, check_rollout, warm_start_init

    chunk = np.stack([np.arange(8, dtype=np.float32) * 0.1, np.full(8, 2.0, np.float32)], axis=1)  # (h_a=8, A=2)
    init = warm_start_init(chunk, 3)
    assert init.shape == chunk.shape
    assert np.allclose(init[:5], chunk[3:]) and np.allclose(init[5:, 0], [0.8, 0.9, 1.0])  # keeps moving, no hold
    assert check_rollout(EvalConfig(execute=4, warm_start=True), 8, 8) == 4
    with pytest.raises(ValueError, match="unexecuted rest"):
        check_rollout(EvalConfig(warm_start=True), 8, 8)


def test_ensembling_blends_the_overlap_with_the_previous_chunk_and_needs_one(tiny_checkpoint):
    from factory.sim.evaluation import EvalConfig, check_rollout, ensemble_chunk

    old = np.zeros((8, 2), np.float32)
    new = np.ones((8, 2), np.float32)
    out = ensemble_chunk(new, old, 4, 0.5)  # overlap: the old chunk's steps 4..7 = the new one's 0..3
    np.testing.assert_allclose(out[:4, 0], [0.5, 0.625, 0.75, 0.875])  # weight on the old: 0.5 falling to 0
    np.testing.assert_array_equal(out[4:], new[4:])
    assert check_rollout(EvalConfig(execute=4, ensemble=0.5), 8, 8) == 4
    with pytest.raises(ValueError, match="chunks that overlap"):
        check_rollout(EvalConfig(ensemble=0.5), 8, 8)
    # The tiny preset executes its whole chunk: nothing overlaps, so the option is refused.
    cmd = [sys.executable, "-m", "trainer.cli", "eval", "--checkpoint", str(tiny_checkpoint), "--episodes", "1"]
    r = subprocess.run([*cmd, "--ensemble", "0.5"], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "trainer eval: error: --ensemble: ensembling needs chunks that overlap: execute (60) must be below h_a (60)"
    ]
    r = subprocess.run([*cmd, "--ensemble", "1.0"], capture_output=True, text=True)
    assert r.returncode == 2 and "--ensemble must be in [0, 1), got 1.0" in r.stderr
    r = subprocess.run(
        [*cmd, "--ensemble", "0.5", "--execute", "30", "--time-limit", "3", "--json", "--threads", "1"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["ensemble"] == 0.5  # recorded with the metrics


def test_timeouts_that_turned_the_object_are_counted():
    from factory.sim.evaluation import EvalResult

    traj = [np.zeros((31, 9)), np.zeros((31, 9)), np.zeros((11, 9))]  # two ran the 3 s limit, one stopped early
    r = EvalResult(
        np.array([False, False, True]),
        np.array([0.2, 0.2, 0.01]),
        np.array([1.0, 3.0, 0.1]),
        traj,
        1.0,
        0.1,
        initial_orientation_error=np.array([3.1, 3.1, 3.1]),
        time_limit=3.0,
    )
    m = r.metrics()
    assert (m["failures"], m["timeouts"], m["timeouts_partly_turned"]) == (2, 2, 1)
    assert m["success_duration_s_mean"] == pytest.approx(1.0)


def test_a_checkpoint_loads_and_acts_identically_on_cpu(tiny_checkpoint):
    from trainer.device import resolve_device
    from trainer.policy import load_policy

    ck = torch.load(tiny_checkpoint, weights_only=True)
    assert all(v.device.type == "cpu" for v in ck["ema"].values()) and ck["meta"]["device"] in ("cpu", "cuda")
    rng = np.random.default_rng(0)
    a, b = load_policy(tiny_checkpoint, "cpu"), load_policy(tiny_checkpoint, resolve_device("cpu"))
    obs = rng.normal(size=(4, a.cfg.obs_horizon, a.state_dim)).astype(np.float32)
    goal = rng.normal(size=(4, 3)).astype(np.float32)
    x = a.act(obs, goal, torch.Generator().manual_seed(3))
    assert np.array_equal(x, b.act(obs, goal, torch.Generator().manual_seed(3)))
    if torch.cuda.is_available():  # the same network on CUDA (bf16 autocast) stays close to the CPU answer
        c = load_policy(tiny_checkpoint, "cuda").act(obs, goal, torch.Generator().manual_seed(3))
        assert np.abs(c - x).max() < 0.05


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
@pytest.mark.parametrize(
    "cmd",
    [
        ("trainer.cli", "--dataset", "v1"),
        ("trainer.cli", "eval", "--checkpoint", "CK"),
        ("deploy.cli", "--checkpoint", "CK"),
    ],
)
def test_device_cuda_without_cuda_is_a_one_line_error(cmd, tiny_checkpoint):
    args = [str(tiny_checkpoint) if a == "CK" else a for a in cmd]
    r = subprocess.run([sys.executable, "-m", *args, "--device", "cuda"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no CUDA device is available" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1  # the message alone, no traceback


def test_learning_curve_script_draws_the_snapshots(tiny_dataset, tmp_path):
    store, version = tiny_dataset
    run = tmp_path / "run"
    tr = Trainer(store, version, preset("tiny", seed=5, epochs=1), run, {}, snapshot_steps=(3, 6))
    tr.run()
    assert sorted(p.name for p in run.glob("step-*.pt")) == ["step-0000003.pt", "step-0000006.pt"]
    png = tmp_path / "curve.png"
    script = str(Path(__file__).resolve().parent.parent / "bench" / "learning_curve.py")
    cmd = [sys.executable, script, "--run", f"tiny={run}", "--episodes", "2", "--time-limit", "3", "--png", str(png)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert [p["step"] for p in out["curves"]["tiny"]] == [3, 6] and all(
        p["episodes"] == 2 for p in out["curves"]["tiny"]
    )
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    cached = json.loads((run / "curve.json").read_text())
    assert len(cached) == 2  # a second call re-evaluates nothing
    r = subprocess.run(cmd[:-2] + ["--png", str(tmp_path / "again.png")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and json.loads(r.stdout.strip().splitlines()[-1])["curves"] == out["curves"]
    r = subprocess.run([sys.executable, script, "--run", f"x={tmp_path}"], capture_output=True, text=True)
    assert r.returncode == 2 and "no step-*.pt" in r.stderr


def test_learning_curve_extends_a_finished_constant_schedule_run(tiny_dataset, tmp_path):
    """--extend-to trains a finished run on from its latest.pt, adds checkpoints, and evaluates
    only the new ones; a cosine run is refused with one line and exit 2."""
    store, version = tiny_dataset
    script = str(Path(__file__).resolve().parent.parent / "bench" / "learning_curve.py")
    run = tmp_path / "run"
    cfg = preset("tiny", seed=5, epochs=1, lr_schedule="constant")
    Trainer(store, version, cfg, run, {}, snapshot_steps=(4, 8)).run()
    common = [sys.executable, script, "--run", f"tiny={run}", "--episodes", "1", "--time-limit", "2"]
    common += ["--png", str(tmp_path / "c.png")]
    assert subprocess.run(common, capture_output=True, text=True, timeout=600).returncode == 0
    before = json.loads((run / "curve.json").read_text())
    r = subprocess.run(
        [*common, "--extend-to", "16", "--every", "4", "--home", str(store.home)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    assert [p["step"] for p in json.loads(r.stdout.strip().splitlines()[-1])["curves"]["tiny"]] == [4, 8, 12, 16]
    after = json.loads((run / "curve.json").read_text())
    assert len(after) == 4 and all(after[k] == v for k, v in before.items())  # the old points are kept
    assert torch.load(run / "latest.pt", weights_only=True)["step"] == 16
    cos = tmp_path / "cos"
    Trainer(store, version, preset("tiny", seed=5, epochs=1), cos, {}, snapshot_steps=(8,)).run()
    r = subprocess.run(
        [sys.executable, script, "--run", f"c={cos}", "--extend-to", "16", "--every", "8", "--home", str(store.home)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 2 and "only a constant-schedule run can be extended" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_scaling_script_trains_nested_sizes_of_one_job_once(tiny_dataset, tmp_path):
    """bench/scaling.py: the smaller size is the job's first demos by attempt, each cell is
    trained and evaluated on the same episodes, and a second call redoes nothing."""
    version = tiny_dataset[1]
    store = copy_version(*tiny_dataset, tmp_path / "home")  # the script derives the smaller size beside it
    script = str(Path(__file__).resolve().parent.parent / "bench" / "scaling.py")
    row = tmp_path / "row"
    cmd = [sys.executable, script, "--source", f"greedy={store.home}:{version}", "--sizes", "2,1"]
    cmd += ["--out", str(row), "--preset", "tiny", "--epochs", "1", "--episodes", "2", "--time-limit", "3"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    cells = {c["size"]: c for c in out["cells"]}
    assert sorted(cells) == [1, 2] and cells[2]["version"] == version
    small = store.manifest(cells[1]["version"])
    assert small["num_demos"] == 1 and small["lineage"]["rule"]["keep"]["measure"] == "attempt"
    full = store.manifest(version)
    first = min(range(2), key=lambda i: full["demos"][i]["attempt"])
    assert small["demos"][0]["demo_seed"] == full["demos"][first]["demo_seed"]
    for c in cells.values():
        assert c["evals"]["2960"]["success_rate"] in (0.0, 0.5, 1.0)
    assert out["budget"] == {"preset": "tiny", "epochs": 1, "seed": 0, "threads": 1}
    stamps = {p: p.stat().st_mtime_ns for p in row.rglob("*.pt")}
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert again.returncode == 0 and json.loads(again.stdout.strip().splitlines()[-1]) == out
    assert {p: p.stat().st_mtime_ns for p in row.rglob("*.pt")} == stamps  # nothing retrained
    bad = subprocess.run(cmd[:4] + ["--sizes", "a", "--out", str(row)], capture_output=True, text=True)
    assert bad.returncode == 2 and "--sizes" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


def test_sampler_recovers_the_sequence_an_exact_denoiser_knows():
    """With a denoiser that predicts the true noise for a known x0, the strided ancestral sampler
    (and its warm-started variant) must land on x0, and caching the condition changes nothing."""
    from trainer.model import DDPM

    ddpm = DDPM(100)
    x0 = torch.linspace(-0.9, 0.9, 2 * 8 * 3).reshape(2, 8, 3)

    class Exact(torch.nn.Module):
        def forward(self, x, k, obs, goal):
            ab = ddpm.alpha_bar[k].view(-1, 1, 1)
            return (x - ab.sqrt() * x0) / (1 - ab).sqrt()

    class Cached(Exact):
        calls = 0

        def encode(self, obs, goal):
            Cached.calls += 1
            return obs

        def denoise(self, x, k, context):
            return self.forward(x, k, context, None)

    obs, goal = torch.zeros(2, 1, 1), torch.zeros(2, 3)
    for steps in (20, 5):
        x = ddpm.sample(Exact(), x0.shape, obs, goal, steps, torch.Generator().manual_seed(0))
        assert torch.allclose(x, x0, atol=1e-4)
        y = ddpm.sample(Cached(), x0.shape, obs, goal, steps, torch.Generator().manual_seed(0))
        assert torch.equal(x, y)
    assert Cached.calls == 2  # one encoding per chunk, not one per denoising step
    warm = ddpm.sample(Exact(), x0.shape, obs, goal, 20, torch.Generator().manual_seed(0), init=x0 + 0.05)
    assert torch.allclose(warm, x0, atol=1e-4)
    # The deterministic DDIM path lands on x0 too, from any start, and with a given start the
    # generator is never drawn from.
    start = torch.randn((1, 8, 3), generator=torch.Generator().manual_seed(9))
    for steps in (20, 3):
        gen = torch.Generator().manual_seed(0)
        before = gen.get_state()
        x = ddpm.sample(Exact(), x0.shape, obs, goal, steps, gen, kind="ddim", start_noise=start)
        assert torch.allclose(x, x0, atol=1e-4) and torch.equal(gen.get_state(), before)
    # DDIM's defining property: every step stays on the path of one noise. With the exact
    # denoiser, x at step k is sqrt(ab_k) x0 + sqrt(1 - ab_k) e for the e that the start implies.
    seen = []

    class Recording(Exact):
        def forward(self, x, k, obs, goal):
            seen.append((int(k[0]), x.clone()))
            return super().forward(x, k, obs, goal)

    ddpm.sample(Recording(), x0.shape, obs, goal, 5, kind="ddim", start_noise=start)
    ab = ddpm.alpha_bar
    e = (start - ab[99].sqrt() * x0) / (1 - ab[99]).sqrt()
    assert [k for k, _ in seen] == ddpm.timesteps(5)
    for k, x in seen:
        # (float32: the start carries x0 at sqrt(ab_99) = 5e-4, so x0 comes back to about 1e-4)
        assert torch.allclose(x, ab[k].sqrt() * x0 + (1 - ab[k]).sqrt() * e, atol=5e-4), k
    with pytest.raises(ValueError, match="sampler must be one of ddpm, ddim"):
        ddpm.sample(Exact(), x0.shape, obs, goal, 5, kind="euler")


def test_ddpm_schedule_and_posterior_step_match_their_closed_forms():
    """The cosine schedule telescopes: alpha_bar_k = f(k + 1) / f(0) with f(t) = cos^2(((t / T) + s)
    / (1 + s) * pi / 2) wherever beta is below its clamp; the strides are evenly spaced; one
    sampler step from x_t is the Gaussian posterior q(x_prev | x_t, x0) across the stride."""
    import math

    from trainer.model import DDPM

    T, s = 100, 0.008
    ddpm = DDPM(T)

    def f(t):
        return math.cos((t / T + s) / (1 + s) * math.pi / 2) ** 2

    ab = ddpm.alpha_bar.double()
    for k in range(T - 1):  # the last beta is clamped at 0.999
        assert ab[k].item() == pytest.approx(f(k + 1) / f(0), rel=1e-5, abs=1e-7)
    assert torch.all(ab[1:] < ab[:-1]) and 0.999 < ab[0] < 1
    assert ddpm.timesteps(5) == [99, 74, 50, 25, 0]
    assert ddpm.timesteps(3, 40) == [40, 20, 0]
    x0 = torch.tensor([0.3, -0.5]).reshape(1, 2, 1)
    eps = torch.tensor([0.7, 0.2]).reshape(1, 2, 1)
    k = torch.tensor([60])
    a = ab[60].float()
    assert torch.allclose(ddpm.add_noise(x0, eps, k), a.sqrt() * x0 + (1 - a).sqrt() * eps)

    class Zero(torch.nn.Module):  # predicts no noise, so x0_hat = clamp(x_t / sqrt(alpha_bar_t))
        def forward(self, x, k, obs, goal):
            return torch.zeros_like(x)

    gen = torch.Generator().manual_seed(3)
    out = ddpm.sample(Zero(), (1, 2, 1), torch.zeros(1, 1, 1), torch.zeros(1, 3), 3, gen)
    g = torch.Generator().manual_seed(3)
    x = torch.randn((1, 2, 1), generator=g)
    ks = ddpm.timesteps(3)  # [99, 50, 0]
    a_ = ddpm.alpha_bar
    for i, kk in enumerate(ks[:-1]):
        at, ap = a_[kk], a_[ks[i + 1]]
        x0_hat = (x / at.sqrt()).clamp(-1, 1)
        beta = 1 - at / ap
        mean = ap.sqrt() * beta / (1 - at) * x0_hat + (1 - beta).sqrt() * (1 - ap) / (1 - at) * x
        x = mean + (beta * (1 - ap) / (1 - at)).sqrt() * torch.randn((1, 2, 1), generator=g)
    assert torch.allclose(out, (x / a_[0].sqrt()).clamp(-1, 1), atol=1e-6)


def test_two_ray_train_workers_train_checkpoint_and_resume(tiny_dataset, tmp_path):
    # trainer --workers 2 on CPU: Ray Train's TorchTrainer with DDP over gloo, in its own
    # embedded Ray. Rank 0 writes the checkpoints, holding both ranks' generator states.
    # (Ray Train keeps its storage in the home: a copy.)
    version = tiny_dataset[1]
    store = copy_version(*tiny_dataset, tmp_path / "home")
    out = tmp_path / "ddp"
    common = ("--dataset", version, "--home", str(store.home), "--preset", "tiny", "--out", str(out), "--workers", "2")
    r = trainer_cli(*common, "--epochs", "1")
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip().splitlines()[-1] == str(out / "best.pt")
    ck = torch.load(out / "latest.pt", weights_only=True)
    steps = ck["step"]
    assert ck["meta"]["workers"] == 2 and len(ck["rank_rng"]) == 2 and ck["epoch"] == 1 and steps == 256 // 32
    # each rank draws its own noise (and its own windows: StepBatches is seeded with the rank)
    assert not torch.equal(ck["rank_rng"][0]["gen"], ck["rank_rng"][1]["gen"])
    # Resuming with more epochs would stretch the schedule of a run in progress: refused before
    # any worker starts.
    r = trainer_cli(*common, "--epochs", "2", "--resume")
    assert r.returncode == 2 and "epochs is 1 in its checkpoint, 2 here" in r.stderr
    # A two-epoch run interrupted after its first epoch: the checkpoint relabelled as one.
    ck["config"]["epochs"] = 2
    torch.save(ck, out / "latest.pt")
    r = trainer_cli(*common, "--epochs", "2", "--resume")
    assert r.returncode == 0, r.stderr[-3000:]
    ck = torch.load(out / "latest.pt", weights_only=True)
    assert ck["epoch"] == 2 and ck["step"] == 2 * steps
    assert [json.loads(x)["epoch"] for x in (out / "train_log.jsonl").read_text().splitlines()] == [1, 2]
    # A two-worker checkpoint resumed on one worker would replay rank 0's stream only: refused.
    r = trainer_cli(*common[:-2], "--epochs", "2", "--resume")
    assert r.returncode == 2 and "workers is 2 in its checkpoint, 1 here (resume it with --workers 2)" in r.stderr


# --- speed without changing what is computed ----------------------------------------------
def test_the_fast_mish_equals_torchs_in_value_and_gradient():
    from trainer.model import Mish, _MishFunction

    x = torch.cat(
        [torch.linspace(-60, 60, 2001, dtype=torch.float64), torch.tensor([0.0, 1e4, -1e4], dtype=torch.float64)]
    )
    x.requires_grad_(True)
    y = Mish()(x)
    (g,) = torch.autograd.grad(y.sum(), x)
    x2 = x.detach().clone().requires_grad_(True)
    y2 = torch.nn.functional.mish(x2)
    (g2,) = torch.autograd.grad(y2.sum(), x2)
    torch.testing.assert_close(y, y2, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(g, g2, rtol=1e-10, atol=1e-12)
    assert torch.autograd.gradcheck(
        _MishFunction.apply, (torch.randn(64, dtype=torch.float64, requires_grad=True) * 4,)
    )
    xf = torch.randn(4, 32, 16) * 5
    torch.testing.assert_close(Mish()(xf), torch.nn.functional.mish(xf), rtol=1e-5, atol=1e-6)


def test_compiled_and_eager_models_give_the_same_loss_on_one_batch(tiny_dataset, tmp_path):
    """`trainer --compile` trains the compiled module on the plain module's parameters: the loss
    it computes on a batch is the eager one (float rounding aside)."""
    store, version = tiny_dataset
    tr = Trainer(store, version, preset("tiny", seed=0), tmp_path, {})
    batch = make_batch(tr.train, tr.norm, np.random.default_rng(0), 16)
    eager = diffusion_loss(tr.model, tr.ddpm, batch, torch.Generator().manual_seed(0))
    compiled = diffusion_loss(torch.compile(tr.model), tr.ddpm, batch, torch.Generator().manual_seed(0))
    torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-6)


def test_companded_offsets_train_and_act_in_physical_units(tiny_dataset, tmp_path):
    """delta_power P: the network learns sign(z)|z|^P of the normalised offsets z; the policy
    expands its samples back, so the recorded windows and the actions are in radians either way."""
    from trainer.data import compand, expand
    from trainer.policy import load_policy

    z = np.linspace(-1, 1, 101)
    np.testing.assert_allclose(expand(compand(z, 0.5), 0.5), z, atol=1e-12)
    np.testing.assert_allclose(compand(np.array([0.04, -0.25]), 0.5), [0.2, -0.5])
    store, version = tiny_dataset
    tr = Trainer(store, version, preset("tiny", seed=0, delta_power=0.5, epochs=1), tmp_path, {})
    lin = make_batch(tr.train, tr.norm, np.random.default_rng(1), 32)
    comp = make_batch(tr.train, tr.norm, np.random.default_rng(1), 32, delta_power=0.5)
    torch.testing.assert_close(comp.actions, torch.from_numpy(compand(lin.actions.numpy(), 0.5)).float())
    assert comp.actions.abs().mean() > lin.actions.abs().mean()  # small offsets widened
    tr.run()
    policy = load_policy(tmp_path / "latest.pt")
    assert policy.cfg.delta_power == 0.5
    o, a, g, _ = tr.train.sample(np.random.default_rng(2), 4)
    out = policy.act(o, g, torch.Generator().manual_seed(0))
    # within the trained range of offsets around the last observed joints
    q = o[:, -1:, o.shape[2] - a.shape[2] :]
    lo, hi = tr.norm.lo["delta"], tr.norm.hi["delta"]
    assert np.all(out - q >= lo - 1e-4) and np.all(out - q <= hi + 1e-4)
    with pytest.raises(ValueError, match="delta_power must be in"):
        preset("tiny", delta_power=1.5)
