"""A job's counters add up: every progress report counts attempts as the version will (in attempt
order, never more accepted than the target), a finished shard's attempts past the version's last
demo are shown as discarded, and the last report, the job's counters and the manifest agree."""

from schemas.job import JobSpec
from workers.job import run_job
from workers.schedule import Progress


def _s(accepted: bool, reason: str = "chunk 1: the object left the pose bounds at sample 3") -> dict:
    return {"accepted": accepted, "reject_reason": "" if accepted else reason}


def test_a_shard_that_runs_past_the_target_is_discarded_not_accepted():
    p = Progress(target=4)
    # Shard 1 finished first: counted as it stands, shard 0 still running.
    p.tally({1: [_s(True), _s(True), _s(False)]})
    assert (p.attempted, p.accepted, p.rejected, p.discarded) == (3, 2, 1, 0)
    # Shard 0 then fills the target early in shard 1: shard 1's tail is made, not counted.
    p.tally({0: [_s(True), _s(False), _s(True)], 1: [_s(True), _s(True), _s(False)]})
    assert (p.attempted, p.accepted, p.rejected, p.discarded, p.made) == (5, 4, 1, 1, 6)
    assert p.reasons == {"left the pose bounds": 1}
    assert p.accepted <= p.target and p.attempted + p.discarded == p.made


def test_progress_reports_the_job_counters_and_the_manifest_agree(ray_info, tmp_path):
    # Shards of 3 for 2 demos: the first shard holds more attempts than the version needs.
    spec = JobSpec(task="iiwa_bimanual", planner="greedy", num_demos=2, seed=3, shard_size=3, workers=1)
    seen = []
    res = run_job(spec, tmp_path, on_progress=lambda p: seen.append(p.to_dict()))
    man = res.manifest
    assert seen and all(d["accepted"] <= spec.num_demos for d in seen)
    last = seen[-1]
    assert (last["attempted"], last["accepted"], last["rejected"]) == (
        man.num_demos_attempted,
        man.num_demos,
        man.num_demos_attempted - man.num_demos,
    )
    assert last["discarded"] == man.generation.discarded_attempts == 3 - man.num_demos_attempted
    assert res.counts["discarded"] == last["discarded"] and res.counts["attempted"] == last["attempted"]


def test_a_job_database_from_before_the_discarded_counter_gets_it(tmp_path):
    """A service started on a home whose jobs table predates `discarded` adds the column (its
    jobs read 0) instead of failing on every query."""
    import sqlite3

    from api.db import SCHEMA, JobDB

    old = SCHEMA.replace("    discarded INTEGER NOT NULL DEFAULT 0,\n", "")
    assert old != SCHEMA
    con = sqlite3.connect(tmp_path / "jobs.db")
    con.executescript(old)
    con.execute(
        "INSERT INTO jobs (id, spec, spec_sha256, state, created_at, attempted, accepted, rejected) "
        "VALUES ('job-1', '{}', 'x', 'succeeded', 0, 5, 4, 1)"
    )
    con.commit()
    con.close()
    db = JobDB(tmp_path / "jobs.db")
    job = db.get("job-1")
    assert job is not None and (job["attempted"], job["accepted"], job["discarded"]) == (5, 4, 0)
    assert db.update("job-1", discarded=2) and db.get("job-1")["discarded"] == 2
    db.close()
