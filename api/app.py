"""The job service: REST API for generation jobs and datasets, plus the dashboard.

State lives in SQLite (`<home>/jobs.sqlite3`); jobs run on the embedded Ray (or $RAY_ADDRESS)
through `api.jobs.JobManager`. Dataset statistics come from manifests only.
"""

from __future__ import annotations

import asyncio
from contextlib import asynccontextmanager
from typing import Annotated

from fastapi import Depends, FastAPI, Header, HTTPException, Query, Request, Response
from fastapi import Path as PathParam
from fastapi.sse import EventSourceResponse, ServerSentEvent

from api.db import JobDB, KeyConflict
from api.errors import store_http_error
from api.jobs import CancelRefused, JobManager
from api.limits import RequestLimits
from api.security import TokenGuard
from factory.data.format import VERSION_PATTERN, StoreError
from factory.data.store import open_store
from schemas.api import Catalog, DatasetList, DatasetSummary, DemoTrajectories, Health, Job, JobEvent, JobList
from schemas.derive import DeriveRule
from schemas.job import JOB_ID_PATTERN, TERMINAL_STATES, JobSpec, JobState
from schemas.manifest import DatasetViews, Manifest, load_all, load_manifest, load_views

TOKEN_ENV = "FACTORY_API_TOKEN"
MAX_BODY = 64 * 1024  # bytes, counted as received (chunked too); a job spec is a few hundred
VersionParam = Annotated[str, PathParam(pattern=VERSION_PATTERN, description="v1, v2, ...")]
JobIdParam = Annotated[str, PathParam(pattern=JOB_ID_PATTERN, max_length=16)]
KeyHeader = Annotated[str | None, Header(alias="Idempotency-Key", max_length=200, pattern=r"^[\x21-\x7e]+$")]


def _job_out(row: dict) -> Job:
    return Job(**{k: v for k, v in row.items() if k not in ("spec_sha256", "idempotency_key")})


def create_app(home=None, host: str = "127.0.0.1", token: str | None = None, max_running: int = 4) -> FastAPI:
    """The FastAPI app; refuses to build without a token when it will listen beyond loopback."""
    require_token = TokenGuard(host, token, TOKEN_ENV)  # mutating routes depend on it
    store = open_store(home)
    store.check()  # an unreachable bucket or refused credentials: one line now, not at the first request

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        from cluster.ray_runtime import ensure_ray

        store.local.mkdir(parents=True, exist_ok=True)
        db = JobDB(store.local / "jobs.sqlite3")  # this machine's, also for a bucket home
        app.state.ray = ensure_ray(store.local)  # in the main thread, where Ray installs its signal handlers
        app.state.db = db
        app.state.jobs = JobManager(store, db, max_running=max_running)
        app.state.recovery = app.state.jobs.recover()
        try:
            yield
        finally:
            await asyncio.to_thread(app.state.jobs.shutdown)
            db.close()

    app = FastAPI(
        title="contact-factory",
        version="0.1.0",
        lifespan=lifespan,
        description="Generation jobs for planner-made demonstrations, versioned datasets, dashboard.",
        # The API page is served below with Swagger UI's assets from the package, not a CDN, so
        # that it works on a lab machine without internet; ReDoc has no packaged assets: off.
        docs_url=None,
        redoc_url=None,
    )
    from api.dashboard import add_api_page

    add_api_page(app)
    app.state.store = store

    # Counts body bytes as they arrive (chunked bodies too) and refuses NaN, Infinity and
    # overflowing numbers with a 422 naming the field (api/limits.py).
    app.add_middleware(RequestLimits, max_body=MAX_BODY)

    def get_job(request: Request, job_id: str) -> dict:
        row = request.app.state.db.get(job_id)
        if row is None:
            raise HTTPException(404, f"job {job_id} not found")
        return row

    def get_manifest(version: str) -> Manifest:
        try:
            return load_manifest(store, version)
        except StoreError as e:
            raise store_http_error(e) from None

    # --- jobs --------------------------------------------------------------------------------
    @app.post(
        "/jobs",
        status_code=202,
        response_model=Job,
        dependencies=[Depends(require_token)],
        responses={
            200: {"model": Job, "description": "replay of an earlier submission with this Idempotency-Key"},
            401: {"description": "bearer token required"},
            413: {"description": "body too large"},
        },
    )
    def submit_job(spec: JobSpec, request: Request, response: Response, idempotency_key: KeyHeader = None) -> Job:
        """Queue a generation job; the same Idempotency-Key returns the same job."""
        try:
            row, created = request.app.state.jobs.submit(spec, idempotency_key)
        except KeyConflict:
            raise HTTPException(
                422,
                [
                    {
                        "loc": ["header", "Idempotency-Key"],
                        "type": "idempotency_conflict",
                        "msg": "this Idempotency-Key was used with a different job spec",
                    }
                ],
            ) from None
        response.headers["Location"] = f"/jobs/{row['id']}"
        if not created:
            response.status_code = 200
        return _job_out(row)

    @app.get("/jobs", response_model=JobList)
    def list_jobs(
        request: Request,
        state: Annotated[JobState | None, Query()] = None,
        limit: Annotated[int, Query(ge=1, le=1000)] = 100,
        offset: Annotated[int, Query(ge=0, le=10**9)] = 0,
    ) -> JobList:
        """Jobs, newest first."""
        return JobList(jobs=[_job_out(r) for r in request.app.state.db.list(limit, offset, state)])

    @app.get("/jobs/{job_id}", response_model=Job, responses={404: {"description": "unknown job"}})
    def read_job(job_id: JobIdParam, request: Request) -> Job:
        return _job_out(get_job(request, job_id))

    @app.post(
        "/jobs/{job_id}/cancel",
        status_code=202,
        response_model=Job,
        dependencies=[Depends(require_token)],
        responses={
            404: {"description": "unknown job"},
            401: {"description": "bearer token required"},
            409: {"description": "the job has already published its version"},
        },
    )
    def cancel_job(job_id: JobIdParam, request: Request) -> Job:
        """Stop a queued or running job; nothing is published. A failed or cancelled job is
        returned unchanged; a job that has published its version answers 409 naming it."""
        get_job(request, job_id)
        try:
            return _job_out(request.app.state.jobs.cancel(job_id))
        except CancelRefused as e:
            raise HTTPException(409, str(e)) from None

    def existing_job(job_id: JobIdParam, request: Request) -> str:
        get_job(request, job_id)  # a 404 must happen before the event stream starts
        return job_id

    @app.get(
        "/jobs/{job_id}/events", response_class=EventSourceResponse, responses={404: {"description": "unknown job"}}
    )
    async def job_events(
        request: Request,
        job_id: str = Depends(existing_job),
        last_event_id: Annotated[str, Header(alias="Last-Event-ID", pattern=r"^[0-9]{0,18}$")] = "",
    ):
        """Server-sent events of the job's state and progress; resume with Last-Event-ID. Ends when the job does."""
        db = request.app.state.db
        after = int(last_event_id or 0)
        while True:
            events = await asyncio.to_thread(db.events, job_id, after)
            for ev in events:
                after = ev["id"]
                yield ServerSentEvent(data=JobEvent(**ev).model_dump(), event=ev["type"], id=str(ev["id"]))
            if not events:
                job = await asyncio.to_thread(db.get, job_id)
                if job["state"] in TERMINAL_STATES and not await asyncio.to_thread(db.events, job_id, after):
                    return
                if await request.is_disconnected():
                    return
                await asyncio.sleep(0.25)

    # --- datasets ----------------------------------------------------------------------------
    @app.get("/datasets", response_model=DatasetList)
    def list_datasets() -> DatasetList:
        """Published versions, oldest first, with their headline figures."""
        readable, unreadable = load_all(store)
        return DatasetList(datasets=[DatasetSummary.from_manifest(m) for m in readable], unreadable=unreadable)

    @app.post(
        "/datasets/derive",
        status_code=201,
        response_model=Manifest,
        dependencies=[Depends(require_token)],
        responses={
            200: {"model": Manifest, "description": "the same derivation, published before: its version"},
            404: {"description": "a source version does not exist"},
            422: {"description": "a bad rule, sources that do not go together, or a rule that selects nothing"},
        },
    )
    def derive_dataset(rule: DeriveRule, response: Response) -> Manifest:
        """Publish a version derived from published ones by a rule: demo and chunk filters, a kept
        fraction by rank, a merge, training weights. Its lineage records the sources and rule."""
        from workers.derive import DeriveRefused, derive

        try:
            res = derive(rule, store=store)
        except DeriveRefused as e:
            raise HTTPException(
                422,
                [
                    {
                        "loc": ["body", e.field],
                        "type": "derive_refused",
                        "msg": str(e),
                    }
                ],
            ) from None
        except StoreError as e:
            raise store_http_error(e) from None
        if res.already_published:
            response.status_code = 200
        return res.manifest

    @app.get(
        "/datasets/{version}",
        response_model=Manifest,
        responses={404: {"description": "unknown version"}, 409: {"description": "manifest format not readable"}},
    )
    def read_dataset(version: VersionParam) -> Manifest:
        """The version's whole manifest."""
        return get_manifest(version)

    @app.get(
        "/datasets/{version}/views",
        response_model=DatasetViews,
        responses={404: {"description": "unknown version"}, 409: {"description": "manifest format not readable"}},
    )
    def read_views(version: VersionParam) -> DatasetViews:
        """What the dashboard draws of the version: distance curves and example object paths."""
        get_manifest(version)
        try:
            return load_views(store, version)
        except StoreError as e:
            raise store_http_error(e) from None

    @app.get(
        "/datasets/{version}/demos/{demo}",
        response_model=DemoTrajectories,
        responses={
            404: {"description": "unknown version or demo"},
            409: {"description": "the version's counts disagree with its arrays"},
        },
    )
    def read_demo(version: VersionParam, demo: Annotated[int, PathParam(ge=0, le=10**7)]) -> DemoTrajectories:
        """One demo's executed and planned trajectories."""
        from api.demo_data import demo_trajectories

        man = get_manifest(version)
        if demo >= man.num_demos:
            raise HTTPException(404, f"{version} has {man.num_demos} demos (0 to {man.num_demos - 1})")
        try:
            return demo_trajectories(store, version, demo, man)
        except StoreError as e:
            raise store_http_error(e) from None

    @app.get("/catalog", response_model=Catalog)
    def catalog() -> Catalog:
        """The registered tasks and planners, with one line on each."""
        return Catalog.from_registries()

    @app.get("/healthz", response_model=Health)
    def health(request: Request) -> Health:
        return Health(status="ok", ray=request.app.state.ray, home=str(store.home))

    from api.dashboard import add_dashboard

    add_dashboard(app, store)
    return app
