"""The job service against the real app, a real local Ray and tiny jobs."""

import json
import threading
import time

import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from factory.data.store import Store

pytestmark = pytest.mark.usefixtures("ray_info")


TINY = {"task": "iiwa_bimanual", "planner": "greedy", "num_demos": 1, "seed": 11, "workers": 1, "shard_size": 1}


def wait_for(client, job_id, states=("succeeded", "failed", "cancelled"), timeout=240):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/jobs/{job_id}").json()
        if job["state"] in states:
            return job
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} still {job['state']} after {timeout} s")


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    home = tmp_path_factory.mktemp("svc")
    with TestClient(create_app(home)) as client:
        # Two jobs at once: both run, each publishes its own version.
        ids = []
        for seed in (11, 13):
            r = client.post("/jobs", json={**TINY, "seed": seed})
            assert r.status_code == 202, r.text
            ids.append(r.json()["id"])
        jobs = [wait_for(client, i) for i in ids]
        assert [j["state"] for j in jobs] == ["succeeded", "succeeded"], jobs
        assert sorted(j["version"] for j in jobs) == ["v1", "v2"]
        assert max(j["started_at"] for j in jobs) < min(j["finished_at"] for j in jobs)  # they overlapped
        job = next(j for j in jobs if j["version"] == "v1")
        yield client, job, Store(home)


def test_job_runs_to_a_published_version(service):
    client, job, store = service
    assert job["version"] == "v1" and job["accepted"] >= 1 and job["spec"]["num_demos"] == 1
    assert store.verify("v1") == []
    listed = client.get("/datasets").json()["datasets"]
    assert [d["version"] for d in listed] == ["v1", "v2"] and listed[0]["planner"] == "greedy"
    man = client.get("/datasets/v1").json()
    assert man == store.manifest("v1")
    demo = client.get("/datasets/v1/demos/0").json()
    ex, pl = demo["executed"], demo["planned"]
    assert len(ex["object_pose"]) == len(pl["object_pose"]) == ex["episode_ends"][-1] == man["num_steps"]
    assert len(ex["robot_q"][0]) == 6 and demo["seed"] == man["demos"][0]["demo_seed"]
    assert job["id"] in [j["id"] for j in client.get("/jobs").json()["jobs"]]


def test_location_header_and_unknown_ids(service):
    client, job, _ = service
    assert client.get(f"/jobs/{job['id']}").json()["version"] == "v1"
    assert client.get("/jobs/job-000000000000").status_code == 404
    assert client.get("/jobs/not-a-job").status_code == 422
    assert client.get("/datasets/v9").status_code == 404
    assert client.get("/datasets/v0").status_code == 422
    assert client.get("/datasets/v1/demos/1").status_code == 404
    assert client.post("/jobs/job-000000000000/cancel").status_code == 404


@pytest.mark.parametrize(
    "body, field",
    [
        ({**TINY, "num_demos": 0}, "num_demos"),
        ({**TINY, "num_demos": -1}, "num_demos"),
        ({**TINY, "num_demos": 10**9}, "num_demos"),
        ({**TINY, "bogus": 1}, "bogus"),
        ({**TINY, "task": "allegro"}, "task"),
        ({**TINY, "name": "../x"}, "name"),
        ({**TINY, "name": "a/b"}, "name"),
        ({**TINY, "name": "caf\u00e9"}, "name"),
        ({**TINY, "seed": 1.5}, "seed"),
        ({**TINY, "workers": "many"}, "workers"),
        ({**TINY, "execution": "closed"}, "execution"),
    ],
)
def test_bad_specs_are_422_naming_the_field(service, body, field):
    client, _, store = service
    r = client.post("/jobs", json=body)
    assert r.status_code == 422
    assert field in [str(x) for d in r.json()["detail"] for x in d["loc"]]
    assert store.versions() == ["v1", "v2"]


def test_malformed_and_oversized_bodies(service):
    client, _, _ = service
    r = client.post("/jobs", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422
    r = client.post("/jobs", content=b"x" * 10_000_000, headers={"content-type": "application/json"})
    assert r.status_code == 413


def test_idempotency_key(tmp_path):
    # A paused service (no job slots) keeps the jobs queued, so nothing runs while we look.
    with TestClient(create_app(tmp_path, max_running=0)) as client:
        spec = {**TINY, "num_demos": 3}
        a = client.post("/jobs", json=spec, headers={"Idempotency-Key": "k-1"})
        b = client.post("/jobs", json=spec, headers={"Idempotency-Key": "k-1"})
        assert a.status_code == 202 and b.status_code == 200 and a.json()["id"] == b.json()["id"]
        assert a.headers["location"] == f"/jobs/{a.json()['id']}"
        c = client.post("/jobs", json={**spec, "seed": 99}, headers={"Idempotency-Key": "k-1"})
        assert c.status_code == 422 and c.json()["detail"][0]["loc"] == ["header", "Idempotency-Key"]
        # Concurrent retries with one key make exactly one job.
        ids, barrier = [], threading.Barrier(8)

        def post():
            barrier.wait()
            ids.append(client.post("/jobs", json=spec, headers={"Idempotency-Key": "k-2"}).json()["id"])

        threads = [threading.Thread(target=post) for _ in range(8)]
        [t.start() for t in threads]
        [t.join() for t in threads]
        assert len(set(ids)) == 1
        assert len(client.get("/jobs").json()["jobs"]) == 2
        # Cancelling a queued job is immediate.
        r = client.post(f"/jobs/{ids[0]}/cancel")
        assert r.status_code == 202 and r.json()["state"] == "cancelled"


def test_events_stream_and_resume(service):
    client, job, _ = service
    with client.stream("GET", f"/jobs/{job['id']}/events") as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        text = "".join(r.iter_text())
    events = [json.loads(line[6:]) for line in text.splitlines() if line.startswith("data: ")]
    ids = [e["id"] for e in events]
    assert ids == sorted(ids) and events[0]["data"] == {"state": "queued"}
    assert events[-1]["data"]["state"] == "succeeded" and events[-1]["data"]["version"] == "v1"
    assert any(e["type"] == "progress" for e in events)
    with client.stream("GET", f"/jobs/{job['id']}/events", headers={"Last-Event-ID": str(ids[1])}) as r:
        later = [
            json.loads(line[6:])["id"] for line in "".join(r.iter_text()).splitlines() if line.startswith("data: ")
        ]
    assert later == ids[2:]


def test_cancel_stops_a_running_job_and_publishes_nothing(service):
    client, _, store = service
    job = client.post("/jobs", json={**TINY, "num_demos": 30, "seed": 12}).json()
    wait_for(client, job["id"], states=("running",), timeout=60)
    time.sleep(1.0)
    t0 = time.monotonic()
    client.post(f"/jobs/{job['id']}/cancel")
    done = wait_for(client, job["id"], timeout=30)
    assert done["state"] == "cancelled" and time.monotonic() - t0 < 10
    assert store.versions() == ["v1", "v2"]
    assert not (store.staging_root / job["id"]).exists()


def test_token_required_beyond_loopback(tmp_path, monkeypatch):
    monkeypatch.delenv("FACTORY_API_TOKEN", raising=False)
    with pytest.raises(RuntimeError, match="FACTORY_API_TOKEN"):
        create_app(tmp_path, host="0.0.0.0")
    with TestClient(create_app(tmp_path, host="0.0.0.0", token="s3cret", max_running=0)) as client:
        assert client.post("/jobs", json=TINY).status_code == 401
        assert client.post("/jobs", json=TINY, headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert client.post("/jobs", json=TINY, headers={"Authorization": "Bearer s3cret"}).status_code == 202
        assert client.get("/jobs").status_code == 200  # reads stay open


def test_dashboard_pages_come_from_manifests(service):
    client, _, _ = service
    r = client.get("/")
    assert r.status_code == 200 and 'href="/ui/datasets/v2"' in r.text and "/static/plotly.min.js" in r.text
    r = client.get("/ui/datasets/v1")
    assert r.status_code == 200 and 'data-plot="velocity_linear"' in r.text and 'data-plot="examples"' in r.text
    assert client.get("/ui/compare", params={"a": "v1", "b": "v1"}).status_code == 200
    assert client.get("/ui/datasets/v7").status_code == 404
    js = client.get("/static/plotly.min.js")
    assert js.status_code == 200 and len(js.content) > 1_000_000


def test_dashboard_reads_manifests_only(service, tmp_path):
    # A copy of v1 without any chunk data: every dashboard page and dataset route still answers,
    # which proves they never read arrays on a request.
    import shutil

    from shared_artefacts import copy_version

    _, _, store = service
    home = copy_version(store, "v1", tmp_path / "h").home
    for group in ("data", "meta", "plan"):
        target = home / "datasets" / "v1" / group
        for p in [target, *target.rglob("*")]:
            p.chmod(0o755 if p.is_dir() else 0o644)
        shutil.rmtree(target)
    with TestClient(create_app(home, max_running=0)) as client:
        for path in ("/", "/ui/datasets/v1", "/ui/compare?a=v1&b=v1", "/datasets", "/datasets/v1"):
            assert client.get(path).status_code == 200, path


def test_derive_through_the_api_and_the_dashboard_shows_lineage(service):
    # (Last in this module: it adds a version to the shared service's home.)
    client, _, store = service
    r = client.post("/datasets/derive", json={"sources": ["v1", "v2"], "weights": [1, 2], "name": "both"})
    assert r.status_code == 201, r.text
    man = r.json()
    derived = man["version"]
    assert [s["version"] for s in man["lineage"]["sources"]] == ["v1", "v2"] and man["job"] is None
    assert [d["source"] for d in man["demos"]] == [0, 1] and store.verify(derived) == []
    again = client.post("/datasets/derive", json={"sources": ["v1", "v2"], "weights": [1, 2], "name": "both"})
    assert again.status_code == 200 and again.json()["version"] == derived
    nothing = {"sources": ["v1"], "where": [{"measure": "success", "op": "==", "value": False}]}
    r = client.post("/datasets/derive", json=nothing)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "where"], r.text
    r = client.post(
        "/datasets/derive", json={"sources": ["v1"], "where": [{"measure": "bogus", "op": "==", "value": 1}]}
    )
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][:2] == ["body", "where"]
    assert client.post("/datasets/derive", json={"sources": ["v9"]}).status_code == 404
    assert [d["version"] for d in client.get("/datasets").json()["datasets"]][-1] == derived
    page = client.get(f"/ui/datasets/{derived}").text
    assert f"Lineage of {derived}" in page and 'href="/ui/datasets/v1"' in page and "weights 1:2" in page
    index = client.get("/").text
    assert "derived from v1 + v2" in index
    assert client.get("/datasets").json()["datasets"][-1]["derived_from"] == ["v1", "v2"]


def test_the_api_page_needs_no_cdn(service):
    import re

    client, _, _ = service
    page = client.get("/docs")
    assert page.status_code == 200 and re.findall(r"https?://", page.text) == []
    for src in re.findall(r'(?:src|href)="(/static/swagger-ui/[^"]+)"', page.text):
        assert client.get(src).status_code == 200, src
    assert "swagger-ui-bundle.js" in page.text and "/openapi.json" in page.text
