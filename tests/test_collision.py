"""The planners' collision checks: the batched, distance-only path gives the values of the contact
model's full distance queries to the bit, so the planners it speeds up plan the same bytes."""

import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from factory.contact import ContactModel, clearance
from factory.contact.geometry import (
    box_distance_local,
    cylinder_distance_local,
    point_box_local,
    point_cylinder_local,
)
from factory.planning.collision import first_failure, min_clearance, min_clearances
from factory.sim.demo import start_state
from factory.tasks import get_task

GOLDEN_RRT = Path(__file__).parent / "data" / "golden_rrt_plan.json"


def _reference(cm: ContactModel, q: np.ndarray, robot: int | None) -> float:
    """The smallest clearance from the contact model's full query (normals, witness points)."""
    phi_o, gap = clearance(cm.pm, q)
    if robot is not None:
        sp, pr = cm.pm.spheres.robot, cm.pm.robot_pairs
        phi_o = phi_o[sp == robot]
        gap = gap[(sp[pr[:, 0]] == robot) | (sp[pr[:, 1]] == robot)]
    return float(min(phi_o.min(initial=np.inf), gap.min(initial=np.inf)))


def test_distance_only_kernels_equal_the_full_queries_bit_for_bit():
    rng = np.random.default_rng(3)
    p = rng.normal(0, 0.2, (4000, 3))
    p[:100, :2] = 0.0  # on the axis
    p[100:120] = 0.0
    p[120:400, 2] = rng.choice([-1, 1], 280) * rng.uniform(0.1, 0.3, 280)  # above and below the caps
    for radius, hh in ((0.1, 0.15), (0.05, 0.02)):
        assert np.array_equal(point_cylinder_local(p, radius, hh)[0], cylinder_distance_local(p, radius, hh))
    h = np.array([0.03, 0.05, 0.02])
    p[400:600] = rng.uniform(-h, h, (200, 3))  # inside the box
    assert np.array_equal(point_box_local(p, h)[0], box_distance_local(p, h))


@pytest.mark.parametrize("task_name", ["iiwa_bimanual", "allegro_hand_yaw"])
def test_batched_clearances_do_not_depend_on_the_batch_and_equal_the_full_queries(task_name):
    """The planner's checks (MuJoCo's kinematics kernel, factory.contact.batch_kinematics) give a
    configuration the same bits in any batch, and the contact model's full query (Pinocchio) to
    rounding: the sphere model is the same, only the arithmetic's order differs."""
    task = get_task(task_name)
    cm = ContactModel(task.scene)
    pm = cm.pm
    n_o = pm.n_obj_q
    rng = np.random.default_rng(0)
    lo, hi = pm.model.lowerPositionLimit[n_o:], pm.model.upperPositionLimit[n_o:]
    lo, hi = np.where(np.isfinite(lo), lo, -2.0), np.where(np.isfinite(hi), hi, 2.0)
    qs = np.repeat(pin.neutral(pm.model)[None], 40, axis=0)
    qs[:, :n_o] = start_state(cm, task, rng)[:n_o]
    qs[:, n_o:] = rng.uniform(lo, hi, (40, len(lo)))
    touching = 0
    for robot in (None, *range(len(task.scene.robots))):
        batch = min_clearances(cm, qs, robot)
        ref = np.array([_reference(cm, q, robot) for q in qs])
        np.testing.assert_allclose(batch, ref, rtol=0, atol=1e-12)
        assert [min_clearance(cm, q, robot) for q in qs] == batch.tolist()
        assert min_clearances(cm, qs[::-1][:7], robot).tolist() == batch[::-1][:7].tolist()
        touching += int((ref < 0).sum())
    assert 0 < touching < 40 * (1 + len(task.scene.robots))  # both colliding and free configurations


def test_first_failure_stops_at_the_first_failing_index_and_tests_no_further_block():
    seen = []

    def fails(lo, hi):
        seen.append((lo, hi))
        return np.arange(lo, hi) >= 17

    assert first_failure(fails, 50, block=8) == 17
    assert seen == [(0, 8), (8, 16), (16, 24)]
    assert first_failure(lambda lo, hi: np.zeros(hi - lo, bool), 30, block=8) is None
    assert first_failure(lambda lo, hi: np.ones(hi - lo, bool), 0) is None


def test_contact_rrt_plans_the_recorded_bytes(recorded_here):
    """Contact-RRT with regrasps (grasp sweeps and transit line checks run the batched path)
    against the sha256 of its plan in tests/data/golden_rrt_plan.json: the same seeds, the same
    plan, in any process. Floating-point results may differ with another CPU's vector units or
    library versions, so the check runs where those match the recording."""
    import importlib.metadata as md

    golden = json.loads(GOLDEN_RRT.read_text())
    rec = golden["recorded_with"]
    recorded_here(rec, {k: md.version(k) for k in rec["packages"]})
    from record_golden import rrt_plan_sha256  # tests/record_golden.py: the recipe that recorded it

    segments, sha256 = rrt_plan_sha256()
    assert segments == golden["segments"]
    assert sha256 == golden["sha256"]


def test_grasp_draws_made_in_step_equal_draws_made_one_by_one():
    """sample_arms batches the collision checks of its draws (sweeps, walks, bisection rounds);
    each draw's grasp must be what drawing them one after another from the same generator gives."""
    from factory.planning.grasp import GraspConfig, sample_arms

    task = get_task("iiwa_bimanual")
    cm = ContactModel(task.scene)
    cfg = GraspConfig()
    found = 0
    for seed in range(12):
        q_obj = task.sample_object_pose(np.random.default_rng(seed), None)
        for robot in (0, 1):
            together = sample_arms(cm, task, q_obj, robot, np.random.default_rng(100 + seed), cfg, tries=5)
            rng = np.random.default_rng(100 + seed)
            alone = [sample_arms(cm, task, q_obj, robot, rng, cfg, tries=1)[0] for _ in range(5)]
            for a, b in zip(together, alone):
                assert (a is None) == (b is None)
                if a is not None:
                    found += 1
                    for x, y in zip(a, b):
                        assert x.tobytes() == y.tobytes()
    assert found >= 20  # most draws find a grasp: the comparison is not of Nones
