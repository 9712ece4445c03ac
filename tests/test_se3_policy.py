"""The trainer on SE(3) object poses: features without sign ambiguity, relative goals, runs cut
at orientation jumps, and a policy trained and run on an AllegroHand dataset."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from trainer.data import Episodes, Normalizer, RunTolerance, WindowSampler, load_version
from trainer.pose_features import PLANAR, SE3, for_pose_dim, quat_to_matrix


def _pose(p, r: Rotation):
    return np.r_[p, r.as_quat()]


def test_q_and_minus_q_give_the_same_observation():
    rng = np.random.default_rng(0)
    q = Rotation.random(5, random_state=1).as_quat()
    states = np.column_stack([rng.normal(size=(5, 3)), q, rng.normal(size=(5, 16))]).astype(np.float32)
    flipped = states.copy()
    flipped[:, 3:7] *= -1
    a, b = SE3.state_features(states), SE3.state_features(flipped)
    assert a.shape == (5, 12 + 16)
    np.testing.assert_allclose(a, b, atol=1e-7)
    np.testing.assert_allclose(quat_to_matrix(q), Rotation.from_quat(q).as_matrix(), atol=1e-12)


def test_the_goal_is_the_transform_from_the_current_pose_in_its_frame():
    cur = _pose([0.1, -0.2, 0.05], Rotation.from_euler("xyz", [0.3, -0.5, 1.2]))
    goal = _pose([0.13, -0.18, 0.06], Rotation.from_euler("xyz", [-0.2, 0.4, 2.0]))
    g = SE3.goal_features(goal[None], cur[None])[0]
    rc, rg = Rotation.from_quat(cur[3:]), Rotation.from_quat(goal[3:])
    np.testing.assert_allclose(g[:3], rc.inv().apply(goal[:3] - cur[:3]), atol=1e-12)
    np.testing.assert_allclose(g[3:].reshape(3, 3), (rc.inv() * rg).as_matrix(), atol=1e-12)
    # the goal seen from itself: no offset, no turn; and the same whatever the quaternions' signs
    np.testing.assert_allclose(
        SE3.goal_features(cur[None], cur[None])[0], np.r_[np.zeros(3), np.eye(3).ravel()], atol=1e-12
    )
    neg = goal.copy()
    neg[3:] *= -1
    np.testing.assert_allclose(SE3.goal_features(neg[None], cur[None]), g[None], atol=1e-12)
    # planar poses are passed through (IiwaBimanual's inputs are unchanged)
    x = np.arange(6.0).reshape(2, 3)
    assert PLANAR.goal_features(x, x * 0) is x and PLANAR.state_features(x) is x


def test_a_run_is_cut_where_the_orientation_jumps_at_a_reset():
    """Two chunks of one demo whose reset moved the cube by nothing in position but turned it:
    one run below the tolerance, two above."""
    n = 20
    base = Rotation.from_euler("z", 0.3)
    q = np.zeros((2 * n, 16))

    def episodes(jump):
        r = [base] * n + [Rotation.from_euler("z", 0.3 + jump)] * n
        poses = np.array([_pose([0.0, 0.0, 0.03], x) for x in r])
        states = np.column_stack([poses, q]).astype(np.float32)
        return Episodes(states, q.astype(np.float32), np.array([0, n]), np.array([n, 2 * n]), np.array([0, 0]))

    tol = RunTolerance()
    assert len(episodes(0.01).runs(tol)[0]) == 1
    assert len(episodes(0.2).runs(tol)[0]) == 2  # yaw 0.2 rad > tolerance 0.05
    # a quaternion of the other sign after the reset is the same orientation: still one run
    e = episodes(0.0)
    e.states[n:, 3:7] *= -1
    assert len(e.runs(tol)[0]) == 1


def test_se3_windows_take_goals_from_later_poses_of_the_same_run(tiny_hand_dataset):
    store, version = tiny_hand_dataset
    ep, man, _ = load_version(store, version)
    assert ep.features is SE3 and for_pose_dim(len(man.goal)) is SE3
    s = WindowSampler(ep, 10, 40)
    starts, ends = ep.runs()
    obs_f, _, goal_f, t = s.sample(np.random.default_rng(4), 200)
    obs, _, goal, t2 = s.sample(np.random.default_rng(4), 200, raw=True)
    np.testing.assert_array_equal(t, t2)
    assert obs_f.shape[2] == 12 + 16 and goal_f.shape == (200, 12) and goal.shape == (200, 7)
    np.testing.assert_allclose(goal_f, SE3.goal_features(goal, ep.states[t, :7]), atol=1e-6)
    for i in range(200):
        r = np.searchsorted(ends, t[i], side="right")
        later = ep.states[t[i] + 40 + 1 : ends[r], :7]
        assert np.any(np.all(later == goal[i], axis=1)), "the goal is a later pose of the window's run"
    # the normaliser leaves rotation entries as they are and scales positions by the data
    norm = Normalizer.from_manifest(man)
    assert norm.lo["state"].shape == (28,) and norm.lo["goal"].shape == (12,)
    np.testing.assert_array_equal(norm.lo["state"][3:12], -1)
    np.testing.assert_array_equal(norm.hi["goal"][3:], 1)
    z = norm.normalize("goal", goal_f)
    assert np.all(np.abs(z) <= 1 + 1e-5)


def test_a_policy_trains_on_a_hand_dataset_with_the_task_horizons(tiny_hand_dataset, tmp_path):
    from factory.tasks import get_task
    from trainer.config import preset, with_task_horizons
    from trainer.policy import load_policy
    from trainer.train import Trainer

    store, version = tiny_hand_dataset
    man = store.manifest(version)
    task = get_task(man["task"])
    cfg = with_task_horizons(preset("tiny", seed=1, epochs=1), False, task.obs_horizon, task.action_horizon)
    assert (cfg.obs_horizon, cfg.action_horizon, cfg.execute) == (10, 40, 40)
    tr = Trainer(store, version, cfg, tmp_path, {"code_version": {"git_commit": "test"}})
    tr.run()
    policy = load_policy(tmp_path / "latest.pt")
    assert policy.meta["pose_features"] == "se3" and policy.state_dim == 7 + 16 and policy.goal_dim == 7
    obs, _, goal, _ = tr.train.sample(np.random.default_rng(0), 3, raw=True)
    a = policy.act(obs, goal, torch.Generator().manual_seed(0))
    assert a.shape == (3, 40, 16) and np.all(np.isfinite(a))
    flipped_obs, flipped_goal = obs.copy(), goal.copy()
    flipped_obs[..., 3:7] *= -1
    flipped_goal[:, 3:7] *= -1
    b = policy.act(flipped_obs, flipped_goal, torch.Generator().manual_seed(0))
    np.testing.assert_allclose(a, b, atol=1e-4)  # q and -q: the same chunk


@pytest.mark.parametrize("dim", [3, 7])
def test_the_layout_follows_the_pose_size(dim):
    assert for_pose_dim(dim).pose_dim == dim


def test_the_mixed_sampler_draws_versions_in_the_stated_ratio(tiny_hand_dataset):
    from trainer.mix import DataMix, MixedSampler

    store, version = tiny_hand_dataset
    ep, _, _ = load_version(store, version)
    a = WindowSampler(ep.demo_subset(np.array([0])), 10, 40)
    b = WindowSampler(ep.demo_subset(np.array([1])), 10, 40)
    mix = DataMix(("va", "vb"), (1.0, 5.0))
    s = MixedSampler([a, b], mix.probabilities([a.num_windows, b.num_windows]))
    which, local = s.draw(np.random.default_rng(0), 6000)
    assert abs(np.mean(which == 1) - 5 / 6) < 0.02  # 1:5, whatever the versions' sizes
    assert local[which == 0].max() < a.num_windows and local[which == 1].max() < b.num_windows
    # pooled (no weights): each window equally likely, so versions in proportion to their windows
    pooled = DataMix(("va", "vb")).probabilities([a.num_windows, b.num_windows])
    np.testing.assert_allclose(pooled[0], a.num_windows / (a.num_windows + b.num_windows))
    # fixed indices address the first sampler's windows, then the second's
    obs, act, goal, t = s.sample(np.random.default_rng(1), 2, np.array([0, a.num_windows]))
    o0, _, _, t0 = a.sample(np.random.default_rng(1), 1, np.array([0]))
    np.testing.assert_array_equal(obs[0], o0[0])
    assert t[0] == t0[0] and t[1] == b.t[0]


def test_a_mixed_run_records_each_version_and_its_weight(tiny_hand_dataset, tiny_dataset, tmp_path):
    import shutil

    from shared_artefacts import copy_version

    from trainer.config import preset
    from trainer.errors import BadTrainConfig
    from trainer.mix import DataMix
    from trainer.train import Trainer

    version = tiny_hand_dataset[1]
    store = copy_version(*tiny_hand_dataset, tmp_path / "home")  # another version goes in beside it
    tr = Trainer(store, DataMix((version,)), preset("tiny", seed=1, epochs=1), tmp_path / "one", {})
    assert tr.meta["dataset_version"] == version and tr.meta["manifest_sha256"] == store.manifest_sha256(version)
    with pytest.raises(BadTrainConfig, match="named twice"):
        DataMix((version, version))
    with pytest.raises(BadTrainConfig, match="2 --dataset versions"):
        DataMix(("v1", "v2"), (1.0,))
    # versions of two tasks cannot be trained together (copied into one home to try)
    other_store, other = tiny_dataset
    shutil.copytree(other_store.path(other), store.home / "datasets" / "v99")
    with pytest.raises(BadTrainConfig, match="must be of one task"):
        Trainer(store, DataMix((version, "v99"), (1.0, 5.0)), preset("tiny", seed=1), tmp_path / "two", {})


def test_a_run_on_two_versions_trains_and_its_resume_must_keep_the_weights(tiny_dataset, tmp_path):
    import shutil

    from factory.data.store import Store
    from trainer.config import preset
    from trainer.errors import CheckpointRefused
    from trainer.mix import DataMix
    from trainer.train import Trainer

    src, version = tiny_dataset
    store = Store(tmp_path / "home")
    for name in ("v1", "v2"):  # two versions of one task in one home
        shutil.copytree(src.home / "datasets" / version, store.home / "datasets" / name)
    cfg = preset("tiny", seed=1, epochs=1)
    tr = Trainer(store, DataMix(("v1", "v2"), (1.0, 5.0)), cfg, tmp_path / "run", {})
    latest = tr.run().parent / "latest.pt"
    parts = tr.meta["datasets"]
    assert [p["version"] for p in parts] == ["v1", "v2"] and [p["weight"] for p in parts] == [1.0, 5.0]
    assert tr.meta["dataset_version"] == "v1+v2" and all(
        p["manifest_sha256"] == store.manifest_sha256(p["version"]) for p in parts
    )
    again = Trainer(store, DataMix(("v1", "v2"), (1.0, 5.0)), cfg, tmp_path / "run", {})
    again.load(latest)  # the same mix resumes
    other = Trainer(store, DataMix(("v1", "v2"), (1.0, 2.0)), cfg, tmp_path / "run", {})
    with pytest.raises(CheckpointRefused, match="manifest_sha256"):
        other.load(latest)


def _eval(capsys, *argv):
    from trainer.cli import main

    try:
        rc = main(["eval", *argv])
    except SystemExit as e:
        rc = e.code
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_trainer_eval_runs_a_hand_policy_and_its_hybrid_pair(hand_checkpoint, capsys):
    import json

    ck = str(hand_checkpoint)
    common = ["--episodes", "2", "--seed", "5", "--time-limit", "2", "--threads", "1", "--json"]
    rc, out, err = _eval(capsys, "--checkpoint", ck, "--task", "allegro_hand_hard", *common)
    assert rc == 0, err
    m = json.loads(out.strip().splitlines()[-1])
    assert m["task"] == "allegro_hand_hard" and m["episodes"] == 2 and "dropped" in m and "switched" not in m
    rc, out, err = _eval(capsys, "--checkpoint", ck, "--adjust-checkpoint", ck, "--settle-time", "0.2", *common)
    assert rc == 0, err
    m = json.loads(out.strip().splitlines()[-1])
    assert m["hybrid"]["settle_time"] == 0.2 and m["adjust_checkpoint"] == ck and "switched" in m


@pytest.mark.parametrize(
    "extra,needle",
    [
        (["--task", "iiwa_bimanual"], "--task iiwa_bimanual: the policy was trained on allegro_hand_yaw"),
        (["--switch-tolerance", "0.2"], "--switch-tolerance is for a hybrid policy pair"),
        (["--task", "nope"], "--task: unknown task 'nope'"),
    ],
)
def test_trainer_eval_refuses_options_a_hand_policy_cannot_run(hand_checkpoint, capsys, extra, needle):
    rc, _, err = _eval(capsys, "--checkpoint", str(hand_checkpoint), "--episodes", "1", *extra)
    assert rc == 2 and needle in err and len(err.strip().splitlines()) <= 3  # usage line(s) and one error


def test_a_hybrid_pair_of_planar_policies_is_refused(tiny_checkpoint, capsys):
    ck = str(tiny_checkpoint)
    rc, _, err = _eval(capsys, "--checkpoint", ck, "--adjust-checkpoint", ck, "--episodes", "1")
    assert rc == 2 and "task iiwa_bimanual has a planar object" in err
