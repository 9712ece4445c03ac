"""The paper's data splits of the AllegroHand Easy and Hard tasks (JobSpec.split) and the resting
heights of goals by orientation. Nothing here plans a demo: the samplers and the validation are
tested directly."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError
from scipy.spatial.transform import Rotation

from factory import se3
from factory.contact import ContactModel
from factory.planning.registry import PLANNERS
from factory.sim.demo import make_demo, start_state
from factory.tasks import TASKS, UnsupportedSplit, check_split, get_task
from factory.tasks.base import SPLITS
from schemas.job import JobSpec

CUBE_HALF = 0.03
N = 300
CANON_Q = np.array([c.as_quat() for c in se3.canonical_rotations()])


@pytest.fixture(scope="module")
def easy():
    return get_task("allegro_hand_easy")


@pytest.fixture(scope="module")
def hard():
    return get_task("allegro_hand_hard")


@pytest.fixture
def hand_planners(monkeypatch):
    """The Easy and Hard tasks with a planner to pair them with in a JobSpec (none is registered
    for them yet; once one is, this changes nothing)."""
    for name in ("allegro_hand_easy", "allegro_hand_hard"):
        entry = TASKS.get(name)
        monkeypatch.setitem(TASKS._items, name, replace(entry, planners=entry.planners or ("greedy",)))


def palm_top(task) -> float:
    return float(task.init_pose[2] - task.half_sizes[2])


def angle(a, b) -> float:
    """Rotation angle between two poses (rad)."""
    return se3.pose_errors(a, b)[1]


def is_canonical(rot: Rotation) -> bool:
    return bool(np.max(np.abs(CANON_Q @ rot.as_quat())) > 1 - 1e-9)


def yaw_off_canonical(rot: Rotation) -> float:
    """The smallest vertical turn that takes some canonical orientation to `rot` (inf if none does)."""
    best = np.inf
    for c in se3.canonical_rotations():
        m = (rot * c.inv()).as_matrix()
        if abs(m[2, 2] - 1) < 1e-9:  # a pure turn about the vertical
            best = min(best, abs(float(np.arctan2(m[1, 0], m[0, 0]))))
    return best


# Resting heights -----------------------------------------------------------------------------


def test_resting_height_is_half_the_vertical_extent():
    h = np.full(3, CUBE_HALF)
    assert se3.resting_height(Rotation.identity(), h) == pytest.approx(CUBE_HALF)
    edge = Rotation.from_euler("x", 45, degrees=True)
    assert se3.resting_height(edge, h) == pytest.approx(np.sqrt(2) * CUBE_HALF)
    corner = Rotation.align_vectors([[0, 0, 1]], [np.ones(3) / np.sqrt(3)])[0]  # the (1,1,1) diagonal up
    assert se3.resting_height(corner, h) == pytest.approx(np.sqrt(3) * CUBE_HALF)
    # a corner-down 6 cm cube stands 2.2 cm higher than face-down
    assert se3.resting_height(corner, h) - CUBE_HALF == pytest.approx(0.02196, abs=1e-5)
    # a box: a quarter turn about x stands it on its y side
    box = np.array([0.01, 0.02, 0.05])
    assert se3.resting_height(Rotation.from_euler("x", 90, degrees=True), box) == pytest.approx(0.02)
    assert se3.resting_height(Rotation.from_euler("z", 0.7), box) == pytest.approx(0.05)
    # resting_pose lifts from the face-down resting position
    p = se3.resting_pose([0.1, 0.2, 0.5 + CUBE_HALF], corner, h)
    assert p[2] == pytest.approx(0.5 + np.sqrt(3) * CUBE_HALF) and np.allclose(p[:2], [0.1, 0.2])


def test_goals_rest_at_the_height_their_orientation_needs(easy, hard):
    rng = np.random.default_rng(3)
    top = palm_top(hard)
    lifts = []
    for task in (easy, hard):
        for _ in range(100):
            g = task.sample_goal(rng)
            assert g[2] == pytest.approx(top + se3.resting_height(se3.rotation(g), task.half_sizes))
            lifts.append(g[2] - task.init_pose[2])
    lifts = np.array(lifts)
    assert np.allclose(lifts[:100], 0.0)  # Easy: canonical orientations turned in yaw rest face-down
    assert lifts[100:].min() > 0.0 and lifts[100:].max() > 0.015  # Hard: on edges and corners, higher
    assert lifts.max() <= (np.sqrt(3) - 1) * CUBE_HALF + 1e-12


def test_the_fixed_goals_keep_their_height():
    yaw, iiwa = get_task("allegro_hand_yaw"), get_task("iiwa_bimanual")
    rng = np.random.default_rng(0)
    assert yaw.sample_goal(rng) is yaw.goal and yaw.goal[2] == pytest.approx(yaw.init_pose[2])
    assert iiwa.sample_goal(rng) is iiwa.goal
    assert rng.random() == np.random.default_rng(0).random()  # nothing drawn


# The splits ----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["allegro_hand_easy", "allegro_hand_hard"])
def test_main_starts_are_canonical_within_45_degrees_of_yaw_inside_3_cm(name, easy, hard):
    task = easy if name == "allegro_hand_easy" else hard
    rng = np.random.default_rng(11)
    centre = task.init_pose[:2]
    offsets, yaws, faces = [], [], set()
    for _ in range(N):
        start, goal = task.sample_episode(rng, "main")
        se3.check_pose(start)
        se3.check_pose(goal)
        r = se3.rotation(start)
        offsets.append(start[:2] - centre)
        yaws.append(yaw_off_canonical(r))
        faces.add(tuple(np.round(r.inv().apply([0, 0, 1]))))  # which face is down
        assert start[2] == pytest.approx(task.init_pose[2])  # face-down: the canonical height
        assert goal[2] == pytest.approx(palm_top(task) + se3.resting_height(se3.rotation(goal), task.half_sizes))
        if name == "allegro_hand_easy":
            assert yaw_off_canonical(se3.rotation(goal)) <= np.pi / 4 + 1e-9
    offsets, yaws = np.abs(offsets), np.array(yaws)
    assert offsets.max() <= 0.03 and offsets.max() > 0.025  # the whole +-3 cm box, not the 1 cm one
    assert yaws.max() <= np.pi / 4 + 1e-9 and yaws.max() > np.deg2rad(40)
    assert len(faces) == 6  # every face of the cube comes down


def test_adjustment_starts_at_the_goals_nearest_canonical_orientation(hard):
    rng = np.random.default_rng(5)
    angles = []
    for _ in range(N):
        start, goal = hard.sample_episode(rng, "adjustment")
        rs, rg = se3.rotation(start), se3.rotation(goal)
        assert is_canonical(rs)
        assert np.argmax(np.abs(CANON_Q @ rs.as_quat())) == np.argmax(np.abs(CANON_Q @ rg.as_quat()))
        a = angle(start, goal)
        assert a <= se3.COVERING_RADIUS  # (62.7994 degrees exactly)
        angles.append(a)
        assert start[2] == pytest.approx(hard.init_pose[2])  # face-down
        assert np.all(np.abs(start[:2] - hard.init_pose[:2]) <= hard.init_size / 2 + 1e-12)
        assert goal[2] == pytest.approx(palm_top(hard) + se3.resting_height(rg, hard.half_sizes))
    # uniform goals: the angle's density grows toward the covering radius
    assert np.median(angles) > np.deg2rad(40)


def test_adjustment_uniform_turns_a_canonical_start_by_at_most_63_degrees(easy):
    rng = np.random.default_rng(6)
    angles = []
    for _ in range(N):
        start, goal = easy.sample_episode(rng, "adjustment-uniform")
        assert is_canonical(se3.rotation(start)) and start[2] == pytest.approx(easy.init_pose[2])
        assert np.all(np.abs(start[:2] - easy.init_pose[:2]) <= easy.init_size / 2 + 1e-12)
        assert goal[2] == pytest.approx(palm_top(easy) + se3.resting_height(se3.rotation(goal), easy.half_sizes))
        angles.append(angle(start, goal))
    angles = np.array(angles)
    assert angles.max() <= np.deg2rad(63) + 1e-9 and angles.max() > np.deg2rad(58)
    # uniform in [0, 63 degrees]: a quarter of the turns are below 15.75 degrees
    assert 0.18 < np.mean(angles < np.deg2rad(15.75)) < 0.32


def test_about_15_6_percent_of_uniform_adjustment_goals_lie_nearer_another_canonical_orientation():
    rng = np.random.default_rng(0)
    n, nearer = 4000, 0
    for _ in range(n):
        start, goal = se3.adjustment_uniform_episode(np.zeros(3), rng, np.full(3, CUBE_HALF), (0.0, 0.0))
        qs, qg = se3.rotation(start).as_quat(), se3.rotation(goal).as_quat()
        nearer += int(np.argmax(np.abs(CANON_Q @ qg)) != np.argmax(np.abs(CANON_Q @ qs)))
    assert nearer / n == pytest.approx(0.156, abs=0.02)  # 15.55 % of 10^7 draws


def test_the_covering_radius_of_the_canonical_orientations_is_62_8_degrees():
    rng = np.random.default_rng(1)
    q = Rotation.random(200_000, rng=rng).as_quat()
    worst = 2 * np.arccos(np.min(np.max(np.abs(q @ CANON_Q.T), axis=1)))
    assert np.deg2rad(61.5) < worst <= se3.COVERING_RADIUS + 1e-3
    assert se3.ADJUSTMENT_ANGLE >= se3.COVERING_RADIUS


@pytest.mark.parametrize("split", SPLITS)
def test_splits_are_seeded(easy, split):
    a = easy.sample_episode(np.random.default_rng(9), split)
    b = easy.sample_episode(np.random.default_rng(9), split)
    c = easy.sample_episode(np.random.default_rng(10), split)
    np.testing.assert_array_equal(np.concatenate(a), np.concatenate(b))
    assert not np.allclose(np.concatenate(a), np.concatenate(c))


def test_make_demo_draws_the_split_and_keeps_the_old_order_without_one(easy, monkeypatch):
    """make_demo hands the planner the split's start and goal; without a split the draws are the
    object pose, the robot, then the goal, as every dataset so far was made."""
    seen = {}

    class Stop(Exception):
        pass

    def plan(cm, task, start, rng, cfg):
        seen["start"], seen["goal"] = start, task.goal
        raise Stop

    monkeypatch.setitem(PLANNERS._items, "greedy", replace(PLANNERS.get("greedy"), plan=plan))
    cm = ContactModel(easy.scene)
    world = object()  # never reached: the planner stops the demo
    for split in SPLITS:
        with pytest.raises(Stop):
            make_demo(easy, "greedy", 21, cm=cm, world=world, split=split)
        rng = np.random.default_rng(21)
        obj, goal = easy.sample_episode(rng, split)
        np.testing.assert_array_equal(seen["goal"], goal)
        np.testing.assert_array_equal(seen["start"], start_state(cm, easy, rng, object_pose=obj))
    with pytest.raises(Stop):
        make_demo(easy, "greedy", 21, cm=cm, world=world)
    rng = np.random.default_rng(21)
    start = start_state(cm, easy, rng)
    np.testing.assert_array_equal(seen["start"], start)
    np.testing.assert_array_equal(seen["goal"], easy.sample_goal(rng))


def test_a_task_with_a_fixed_goal_has_no_split():
    rng = np.random.default_rng(0)
    for name in ("allegro_hand_yaw", "iiwa_bimanual"):
        with pytest.raises(ValueError, match="draws no per-demo goal"):
            get_task(name).sample_episode(rng, "main")
        with pytest.raises(UnsupportedSplit, match=f"task '{name}' has a fixed goal"):
            check_split(name, "adjustment")
    check_split("iiwa_bimanual", None)
    # the registry says which tasks draw per-demo goals without building them; it must agree
    for name in TASKS:
        assert TASKS.get(name).per_demo_goals == (getattr(get_task(name), "goal_sampler", None) is not None)


# The job spec, the API and the CLI ------------------------------------------------------------


def test_the_spec_takes_a_split_for_the_easy_and_hard_tasks(hand_planners):
    for task in ("allegro_hand_easy", "allegro_hand_hard"):
        for split in SPLITS:
            assert JobSpec(task=task, num_demos=1, split=split).split == split
    with pytest.raises(ValidationError) as e:
        JobSpec(task="allegro_hand_easy", num_demos=1, split="uniform")
    assert e.value.errors()[0]["loc"] == ("split",)
    for task in ("iiwa_bimanual", "allegro_hand_yaw"):
        with pytest.raises(ValidationError, match="has a fixed goal, so no data split") as e:
            JobSpec(task=task, num_demos=1, split="main")
        assert [err["loc"] for err in e.value.errors()] == [("split",)]


def test_data_identity_and_hash_change_only_when_a_split_is_set(hand_planners):
    spec = JobSpec(num_demos=2)
    # recorded before the split existed: a job without one keeps its identity and its hash
    assert spec.data_identity() == {
        "task": "iiwa_bimanual",
        "planner": "greedy",
        "execution": "closed-loop",
        "num_demos": 2,
        "seed": 0,
        "shard_size": 2,
        "demo_seed_bits": 53,
    }
    assert spec.sha256() == "c5a2b1dda71346a01f5a8b2de424b20ca6364ef9b22a3db8bb0de3932ed44bd3"
    base = JobSpec(task="allegro_hand_hard", num_demos=2)
    assert "split" not in base.data_identity()
    ids = {json.dumps(JobSpec(task="allegro_hand_hard", num_demos=2, split=s).data_identity()) for s in SPLITS}
    assert len(ids | {json.dumps(base.data_identity())}) == 4
    main = JobSpec(task="allegro_hand_hard", num_demos=2, split="main")
    assert main.data_identity()["split"] == "main" and main.sha256() != base.sha256()
    assert JobSpec.model_validate_json(main.model_dump_json()) == main  # the manifest's copy reads back


def test_the_api_refuses_a_bad_split_naming_the_field(tmp_path):
    from api.app import create_app

    client = TestClient(create_app(tmp_path))  # no lifespan: validation answers before any job runs
    for body in ({"num_demos": 1, "split": "bogus"}, {"num_demos": 1, "split": "main"}):
        r = client.post("/jobs", json=body)
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "split"], r.text
    assert "fixed goal" in r.json()["detail"][0]["msg"]
    props = client.get("/openapi.json").json()["components"]["schemas"]["JobSpec"]["properties"]
    assert "split" in props and "adjustment-uniform" in json.dumps(props["split"])


@pytest.mark.parametrize(
    ("task", "split", "message"),
    [
        ("iiwa_bimanual", "bogus", "--split: Input should be 'main', 'adjustment' or 'adjustment-uniform'"),
        ("iiwa_bimanual", "main", "--split: Value error, task 'iiwa_bimanual' has a fixed goal"),
        ("allegro_hand_yaw", "adjustment", "--split: Value error, task 'allegro_hand_yaw' has a fixed goal"),
    ],
)
def test_the_cli_refuses_a_bad_split_with_status_2(task, split, message, tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "api.cli", "generate", "--task", task, "--split", split, "--num-demos", "1"]
        + ["--home", str(tmp_path)],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2 and message in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
