"""The roadmap planner's parts: a cube on an edge is not resting, a pitch turns the resting cube
onto its next face in both simulators, and the primitive library is a content-addressed artefact
that a mismatched build never stands in for."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factory import se3
from factory.contact import ContactModel
from factory.planning.plan import CONTACT, TRANSIT, Segment
from factory.planning.plan_contact import supports
from factory.planning.regrasp import regrasp_of
from factory.planning.roadmap_library import (
    LibraryConfig,
    LibraryMismatch,
    Primitive,
    _tipped,
    build_candidate,
    decode,
    library_bytes,
    library_path,
    load_library,
    relative,
)
from factory.sim.mujoco_model import build_mujoco_world
from factory.sim.rollout import RolloutConfig, chunk_plan, execute_chunks_without_resets
from factory.tasks import get_task


@pytest.fixture(scope="module")
def task():
    return get_task("allegro_hand_easy")


@pytest.fixture(scope="module")
def cm(task):
    return ContactModel(task.scene)


def test_a_cube_balanced_on_an_edge_is_not_resting(task, cm):
    rg = regrasp_of(task)
    rest = task.init_pose
    half = 0.03
    edge = _tipped(rest, half, rest[2] - half, np.pi / 4, rest[0])
    q = np.concatenate([edge, rg.open])
    assert supports(cm, q, rg.rest_gap) >= rg.rest_points  # the old point count let it pass
    assert se3.face_tilt(edge) == pytest.approx(np.pi / 4)
    assert not rg.rests(cm, edge)
    assert rg.rests(cm, rest)
    # Let go on its edge, it topples onto a face.
    down = rg.settle(cm, _tipped(rest, half, rest[2] - half, np.deg2rad(60), rest[0]))
    assert down is not None and se3.face_tilt(down) < rg.rest_tilt


def test_a_pitch_turns_the_resting_cube_onto_its_next_face_in_both_simulators(task, cm):
    """The pitch (tip, topple, push back to the palm's centre), planned by PlanContact from the
    open hand (build seed 7; docs/roadmap.md), then executed in MuJoCo without resets."""
    cfg = LibraryConfig()
    plan = build_candidate(cm, task, "pitch", "canonical", cfg, 7)
    assert plan is not None
    turned = Rotation.from_euler("y", -np.pi / 2)  # toward the fingers
    end = plan.final_q[:7]
    assert (Rotation.from_quat(end[3:7]) * turned.inv()).magnitude() < 0.1  # the next face, in the planning model
    assert se3.face_tilt(end) < regrasp_of(task).rest_tilt
    world = build_mujoco_world(task.scene)
    out = execute_chunks_without_resets(replace(task, goal=end), world, chunk_plan(plan), plan.q0, RolloutConfig(), cm)
    dp, dr = se3.pose_errors(out.final_pose, end)
    assert out.divergences == 0 and out.within_bounds and dp < 0.01 and dr < 0.2  # and the same in MuJoCo
    assert abs(end[0] - task.init_pose[0]) < 0.015  # back near the palm's centre


def _toy_primitives():
    q = np.zeros((3, 23))
    q[:, 6] = 1.0
    q[:, 0] = [0.0, 0.01, 0.02]
    seg = Segment(CONTACT, q, np.zeros((2, 16)))
    return {
        ("yaw+", "canonical"): Primitive("yaw+", "canonical", (seg, Segment(TRANSIT, q[:2], np.ones((1, 16)))), 1.0)
    }


def test_the_library_is_content_addressed_and_a_mismatched_build_is_refused(task, tmp_path):
    a, b = LibraryConfig(), LibraryConfig(seed=1)
    assert a.key(task) != b.key(task) and a.key(task) == LibraryConfig().key(task)
    assert LibraryConfig(pitch_tilt=np.deg2rad(70)).key(task) != a.key(task)
    from dataclasses import asdict

    from factory.planning.roadmap_library import jsonable

    prims = _toy_primitives()
    data = library_bytes(a.key(task), jsonable(asdict(a)), prims)
    lib = decode(data)
    assert lib.key == a.key(task)
    np.testing.assert_array_equal(
        lib.get("yaw+", "canonical").segments[0].q, prims[("yaw+", "canonical")].segments[0].q
    )
    assert (
        decode(library_bytes(a.key(task), jsonable(asdict(a)), prims)).sha256 == lib.sha256
    )  # same content, same hash
    library_path(a.key(task), tmp_path).write_bytes(data)
    assert load_library(task, a, root=tmp_path).sha256 == lib.sha256
    assert load_library(task, b, root=tmp_path) is None  # b's library is not there: it is built, not borrowed
    with pytest.raises(LibraryMismatch, match="the job needs"):
        load_library(task, a, sha256="0" * 64, root=tmp_path)
    library_path(b.key(task), tmp_path).write_bytes(data)  # a's bytes under b's name
    with pytest.raises(LibraryMismatch, match="built with other settings"):
        load_library(task, b, root=tmp_path)


def test_primitives_are_stored_relative_and_re_anchored_at_any_pose(task):
    prim = _toy_primitives()[("yaw+", "canonical")]
    start = se3.yaw_goal(task.init_pose, 0.3)
    rel = relative(prim.anchored(start), start)
    for s, r in zip(prim.segments, rel):
        np.testing.assert_allclose(r.q[:, :3], s.q[:, :3], atol=1e-12)
        assert all(se3.pose_errors(np.r_[0, 0, 0, a[3:7]], np.r_[0, 0, 0, b[3:7]])[1] < 1e-9 for a, b in zip(r.q, s.q))
    moved = prim.anchored(start)[0].q
    np.testing.assert_allclose(moved[:, :3], prim.segments[0].q[:, :3] + start[:3], atol=1e-12)
    assert se3.pose_errors(moved[0, :7], start)[1] < 1e-9


@pytest.fixture(scope="module")
def small_library(task, tmp_path_factory):
    """A library built with a small budget (two candidates per primitive, one MuJoCo start each)
    into a folder of its own."""
    from factory.sim.primitives import ensure_library

    root = tmp_path_factory.mktemp("roadmap")
    cfg = LibraryConfig(candidates=2, wrist_candidates=2, validation_starts=1, confirm_starts=1, wrist_offsets=())
    return root, cfg, ensure_library(task, cfg, root=root)


def test_a_roadmap_plan_follows_its_drawn_path_and_the_same_seed_gives_the_same_bytes(
    task, cm, small_library, monkeypatch
):
    from factory.planning.roadmap import RoadmapConfig, roadmap_plan
    from factory.planning.roadmap_graph import build_graph, nearest_slot, shortest_path
    from factory.planning.roadmap_library import DIR_ENV

    root, lib_cfg, lib = small_library
    monkeypatch.setenv(DIR_ENV, str(root))
    cfg = RoadmapConfig(library=lib_cfg, library_sha256=lib.sha256)
    start = np.concatenate([task.init_pose, task.park])
    goal = se3.with_rotation(task.init_pose[:3], Rotation.from_euler("z", np.pi / 2))  # a 90 degree turn: two yaws
    t = replace(task, goal=goal)
    a = roadmap_plan(cm, t, start, np.random.default_rng(3), cfg)
    b = roadmap_plan(cm, t, start, np.random.default_rng(3), cfg)
    graph = build_graph(lib_cfg.graph)
    drawn = shortest_path(graph, 0, nearest_slot(graph, Rotation.from_quat(goal[3:7])), np.random.default_rng(3))
    assert a.info["path"] == [k for k, _ in drawn] and a.info["library"] == lib.sha256
    assert len(a.segments) == len(b.segments)
    for x, y in zip(a.segments, b.segments):
        assert x.kind == y.kind and x.q.tobytes() == y.q.tobytes() and x.u.tobytes() == y.u.tobytes()
    # Consecutive segments join: each starts where the one before it ended (the cube may settle).
    for x, y in zip(a.segments[:-1], a.segments[1:]):
        np.testing.assert_allclose(x.q[-1][7:], y.q[0][7:], atol=1e-9)
    with pytest.raises(LibraryMismatch):
        roadmap_plan(cm, t, start, np.random.default_rng(3), replace(cfg, library_sha256="f" * 64))


def test_a_job_records_the_library_it_plans_with(task, small_library, monkeypatch):
    from factory.planning.roadmap_library import DIR_ENV
    from schemas.job import JobSpec
    from schemas.manifest import data_identity, identity_sha256, settings_of

    root, lib_cfg, lib = small_library
    monkeypatch.setenv(DIR_ENV, str(root))
    task.planner_settings["roadmap"] = {"library": lib_cfg}
    try:
        settings = settings_of(task, "roadmap", "closed-loop")
        assert settings.planner["library_sha256"] == lib.sha256
        assert settings.planner["library"]["candidates"] == 2
        spec = JobSpec(task="allegro_hand_easy", num_demos=1, split="main")
        other = settings.model_copy(update={"planner": {**settings.planner, "library_sha256": "0" * 64}})
        assert identity_sha256(data_identity(spec, settings, task)) != identity_sha256(data_identity(spec, other, task))
    finally:
        del task.planner_settings["roadmap"]


def test_roadmap_build_is_refused_for_a_task_it_does_not_plan():
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-m", "api.cli", "roadmap", "build", "--task", "iiwa_bimanual"], capture_output=True, text=True
    )
    assert out.returncode == 2 and "--task" in out.stderr


def test_a_tilted_goal_is_met_by_a_held_lean_and_the_fingers_hold_it_at_the_end(task, cm, small_library, monkeypatch):
    """A goal 0.7 rad off every resting pose (on an edge: no face-down cube meets 0.4 rad): the
    final adjustment ends with the cube held tilted, and the plan's last segment holds that
    push's last command and state still (executed closed loop: a correction at every step)."""
    from factory.planning.roadmap import RoadmapConfig, roadmap_plan
    from factory.planning.roadmap_library import DIR_ENV

    root, lib_cfg, lib = small_library
    monkeypatch.setenv(DIR_ENV, str(root))
    cfg = RoadmapConfig(library=lib_cfg, library_sha256=lib.sha256)
    goal = se3.with_rotation(task.init_pose[:3], Rotation.from_euler("x", 0.7))
    t = replace(get_task("allegro_hand_hard"), goal=goal)
    plan = roadmap_plan(cm, t, np.concatenate([task.init_pose, task.park]), np.random.default_rng(1), cfg)
    assert plan.info["path"] == [] and plan.info["leaned"]
    assert t.is_success(plan.final_q[:7]) and se3.face_tilt(plan.final_q[:7]) > 0.3
    push, hold = plan.segments[-2:]
    assert push.kind == CONTACT and hold.kind == CONTACT and hold.num_steps == cfg.hold_steps
    np.testing.assert_array_equal(hold.u, np.repeat(push.u[-1:], cfg.hold_steps, axis=0))
    np.testing.assert_array_equal(hold.q, np.repeat(push.q[-1:], cfg.hold_steps + 1, axis=0))


def test_a_primitive_grasp_closes_again_onto_a_cube_off_its_nominal_pose(task, cm, small_library):
    """Re-closing a stored grasp where the cube was built gives the stored grasp; on a cube 4 mm
    and 0.06 rad off, each finger of it ends the grasp gap from the cube (the stored joints would
    stand off or press in), and one that the cube has left keeps its stored joints."""
    from factory.contact.detection import clearance
    from factory.planning.regrasp import finger_regrasp
    from factory.planning.roadmap import RoadmapConfig, reclose_grasp
    from factory.planning.roadmap_library import start_pose

    _, lib_cfg, lib = small_library
    cfg = RoadmapConfig(library=lib_cfg)
    rg = finger_regrasp(task)
    prim = lib.get("yaw-", "canonical")
    p0 = start_pose(task, "canonical")
    grasp = next(s for s in prim.anchored(p0) if s.kind == TRANSIT and not np.allclose(s.q[-1, 7:], rg.open))
    stored = grasp.q[-1, 7:]
    np.testing.assert_allclose(reclose_grasp(cm, rg, p0, stored, cfg), stored, atol=1e-4)
    off = se3.yaw_goal(p0 + np.array([0.004, -0.003, 0, 0, 0, 0, 0]), 0.06)
    again = reclose_grasp(cm, rg, off, stored, cfg)
    d_new = clearance(cm.pm, np.concatenate([off, again]))[0]
    for f in rg.fingers(cm, tuple(rg.groups)):
        j = list(f.joints)
        if np.allclose(stored[j], np.asarray(rg.open)[j]):
            continue
        if not np.allclose(again[j], stored[j]):
            assert rg.grasp.min_gap <= d_new[list(f.contact)].min() <= rg.grasp.max_gap
    assert not np.allclose(again, stored)


def test_a_start_on_the_wrist_side_begins_with_the_pitch_built_from_there(task):
    from factory.planning.roadmap import RoadmapConfig, _wrist_start

    cfg = RoadmapConfig(library=LibraryConfig(wrist_offsets=(0.014, 0.021)))
    both = {"canonical", "turned", "wrist0", "wrist1"}
    at = lambda dx: task.init_pose + np.array([dx, 0, 0, 0, 0, 0, 0])  # noqa: E731
    assert _wrist_start(task, at(0.005), cfg, both) is None  # within recenter of the centre
    assert _wrist_start(task, at(-0.02), cfg, both) is None  # toward the fingers
    assert _wrist_start(task, at(0.01), cfg, both) == "wrist0"  # pushed 4 mm toward the wrist to it
    assert _wrist_start(task, at(0.019), cfg, both) == "wrist0"  # within recenter of it
    assert _wrist_start(task, at(0.025), cfg, both) == "wrist1"
    assert _wrist_start(task, at(0.03), cfg, both) == "wrist1"  # the furthest there is
    assert _wrist_start(task, at(0.025), cfg, both - {"wrist1"}) == "wrist0"  # a pitch the build left out


def test_a_run_without_resets_records_each_plan_it_made(task, cm, small_library):
    """execute_replanning's rounds (what bench/roadmap.py reports): one per plan made, each naming
    what it ran, the pose its plan ended at and the pose MuJoCo left the cube at."""
    from factory.planning.plan import Plan
    from factory.sim.replan import execute_replanning

    _, _, lib = small_library
    segs = lib.get("yaw-", "canonical").anchored(task.init_pose)
    start = np.concatenate([task.init_pose, task.park])
    first = Plan("roadmap", start, segs, True, 0, {"made": ["yaw-"], "boundaries": [len(segs)], "stage": "goal"})
    refused = {"stage": "connect", "reject": "the start connection did not arrive"}
    asked = []

    def replan(state):
        asked.append(state)
        return Plan("roadmap", state, (), False, 0, refused)

    rounds: list = []
    goal = replace(task, goal=se3.yaw_goal(task.init_pose, 1.0))  # beyond one 45 degree yaw: not met by the first
    out, n = execute_replanning(
        goal, build_mujoco_world(task.scene), first, replan, RolloutConfig(), cm, rounds_out=rounds
    )
    assert n == len(rounds) == 2 and len(asked) == 1
    assert rounds[0].ran == "yaw-" and rounds[0].reject is None and rounds[0].stage == "goal"
    np.testing.assert_array_equal(rounds[0].planned, segs[-1].q[-1][:7])
    np.testing.assert_array_equal(rounds[0].executed, asked[0][:7])  # the next plan starts where MuJoCo left the cube
    assert rounds[1].ran == "whole" and rounds[1].reject == refused["reject"]
    np.testing.assert_array_equal(rounds[1].executed, out.final_state[:7])
