"""Whole plans run once without resets, recorded per demo (JobSpec.no_reset): the default per
planner, the data identity, and a job told to accept only demos whose whole plan met the goal."""

from __future__ import annotations

import json

import pytest

from schemas.job import JobSpec


def test_no_reset_defaults_to_record_for_the_roadmap_and_only_require_is_part_of_the_identity():
    base = JobSpec(task="allegro_hand_easy", num_demos=2, split="main")
    assert base.planner == "roadmap" and base.no_reset_mode == "record"
    assert JobSpec(num_demos=2).no_reset_mode == "off"  # IiwaBimanual's greedy jobs as before
    record = JobSpec(task="allegro_hand_easy", num_demos=2, split="main", no_reset="record")
    require = JobSpec(task="allegro_hand_easy", num_demos=2, split="main", no_reset="require")
    assert "no_reset" not in base.data_identity() and record.data_identity() == base.data_identity()
    assert require.data_identity() == {**base.data_identity(), "no_reset": "require"}
    # A job that does not name it keeps the hash it had before the field existed.
    assert "no_reset" not in json.loads(base.model_dump_json(exclude_none=True))
    assert base.sha256() != record.sha256() != require.sha256()


def test_a_bad_no_reset_mode_names_the_field():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="no_reset"):
        JobSpec(num_demos=1, no_reset="sometimes")


def test_a_job_that_requires_it_accepts_only_demos_whose_whole_plan_met_the_goal(tmp_path):
    """The same attempts under "record" and "require": the same plans and chunked executions,
    each record says how the whole plan did without resets, and "require" accepts exactly those
    accepted demos whose whole plan met the goal, naming the reason for the others."""
    from workers.shard import run_shard

    out = {}
    for mode in ("record", "require"):
        spec = JobSpec(num_demos=2, shard_size=2, seed=11, no_reset=mode)
        out[mode] = run_shard(spec.model_dump_json(), 0, str(tmp_path / mode))["summaries"]
    for rec, req in zip(out["record"], out["require"]):
        assert rec["demo_seed"] == req["demo_seed"] and rec["success"] == req["success"]
        assert isinstance(rec["no_reset_success"], bool) and rec["no_reset_success"] == req["no_reset_success"]
        assert req["accepted"] == (rec["accepted"] and rec["no_reset_success"])
        if rec["accepted"] and not req["accepted"]:
            assert req["reject_reason"].startswith("no reset: the whole plan without resets missed the goal")


def test_a_plan_that_says_it_is_no_demo_is_a_rejection_with_its_reason():
    """A roadmap start that never connected (Plan.info["reject"]) is not published, whatever its
    execution did, and the job counts it under the planner's reason."""
    import numpy as np

    from factory.planning.plan import Plan
    from factory.sim.demo import DemoResult
    from factory.sim.rollout import Rollout
    from factory.tasks import get_task
    from workers.schedule import reason_kind

    task = get_task("allegro_hand_easy")
    q0 = np.concatenate([task.init_pose, task.park])
    executed = Rollout((), True, "", True, 0.0, 0.0)
    for info, accepted in (({}, True), ({"reject": "the start connection did not arrive"}, False)):
        plan = Plan("roadmap", q0, (), False, 0, info)
        s = DemoResult("roadmap", 1, plan, executed, 0.0, 0.0, task.goal).summary(task)
        assert s["accepted"] is accepted and s["success"] is accepted
    assert reason_kind(s["reject_reason"]) == "the start connection did not arrive"
