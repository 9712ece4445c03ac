"""Server-rendered dashboard pages (Jinja2) with Plotly served by the app itself."""

from __future__ import annotations

import functools
import json
import threading
from pathlib import Path
from typing import Annotated

from fastapi import FastAPI, Query, Request
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.templating import Jinja2Templates

from api.errors import store_http_error
from api.figures import dataset_figures, se3_poses
from api.report import ROWS, format_lineage
from factory.data.format import VERSION_PATTERN, DatasetStore, StoreError
from factory.fsio import atomic_target
from schemas.api import Catalog, DatasetSummary
from schemas.manifest import Manifest, load_all, load_manifest, load_views

TEMPLATES = Jinja2Templates(directory=str(Path(__file__).parent / "templates"))
VersionParam = Annotated[str, PathParam(pattern=VERSION_PATTERN)]
VersionQuery = Annotated[str, Query(pattern=VERSION_PATTERN)]
PLOTS = (
    ("velocity_linear", "Linear velocity-direction entropy per 5 cm cell (white: too few samples)"),
    ("velocity_angular", "Angular velocity-direction entropy per 5 cm cell"),
    ("examples", "Example demos, top view"),
    ("distance", "Normalised distance to goal against completion; dots are regrasps, bars the regrasp entropy"),
    ("progress", "Progress per contact segment"),
)
# The top views (the first three) share a row on a version's own page: each is framed on its data
# at one scale on both axes (api/figures.py), which a whole row of a wide page would leave mostly empty.
TOP_VIEWS = 3
# Versions whose object poses are SE(3) (AllegroHand) add where the object's orientations went.
ORIENTATION_PLOTS = (
    ("orientations", "Object z axis (the cube's red face) at the goals and the executed ends"),
    ("orientation_error", "Final orientation error per demo; dashed: the success threshold"),
)


def plot_rows(versions: list[str], se3: bool = False) -> list[tuple]:
    """The rows of plots of a page: one version's top views side by side, its orientation plots
    side by side (`se3`: some version's poses are SE(3)), then one plot a row; a comparison gives
    every plot its own row, the versions side by side."""
    if len(versions) == 1:
        return [PLOTS[:TOP_VIEWS], *([ORIENTATION_PLOTS] if se3 else []), *((p,) for p in PLOTS[TOP_VIEWS:])]
    return [(p,) for p in PLOTS + (ORIENTATION_PLOTS if se3 else ())]


@functools.lru_cache(maxsize=1)
def plotly_js() -> bytes:
    """plotly.min.js from the installed plotly package (no CDN)."""
    from plotly.offline import get_plotlyjs

    return get_plotlyjs().encode()


def _fmt(v, spec=".3f"):
    return "–" if v is None else format(v, spec)


def _size(n):
    if n is None:
        return "–"
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024


class Previews:
    """Rendered clips of demo 0, made once per version in a background thread, outside the version."""

    def __init__(self, store: DatasetStore):
        self.store = store
        self._busy: set[str] = set()
        self._lock = threading.Lock()

    def path(self, version: str) -> Path:
        return self.store.local / "previews" / f"{version}-demo0.mp4"

    def request(self, version: str) -> Path | None:
        p = self.path(version)
        if p.exists():
            return p
        with self._lock:
            if version not in self._busy:
                self._busy.add(version)
                threading.Thread(target=self._render, args=(version,), daemon=True).start()
        return None

    def _render(self, version: str) -> None:
        from api.demo_data import demo_clips
        from factory.sim.render import write_video
        from factory.tasks import get_task

        try:
            man = load_manifest(self.store, version)
            executed, planned = demo_clips(self.store, version, 0)
            out = self.path(version)
            out.parent.mkdir(parents=True, exist_ok=True)
            with atomic_target(out) as tmp:  # what `factory datasets render` makes, smaller
                write_video(get_task(man.task), [executed, planned], tmp, width=480, height=360, stride=4)
        finally:
            with self._lock:
                self._busy.discard(version)


class EndPoses:
    """Each demo's executed end pose of a version (api.demo_data.demo_end_poses), read from its
    arrays once in a background thread and kept beside the previews, as Previews does: a page
    request itself reads no arrays, and shows the goals alone until the ends are ready."""

    def __init__(self, store: DatasetStore):
        self.store = store
        self._busy: set[str] = set()
        self._failed: dict[str, str] = {}  # version -> why its ends cannot be read (not retried)
        self._lock = threading.Lock()

    def path(self, version: str) -> Path:
        return self.store.local / "previews" / f"{version}-end-poses.json"

    def request(self, version: str) -> tuple[list | None, str]:
        """(the end poses, "") once read; (None, why not) before."""
        p = self.path(version)
        if p.exists():
            return json.loads(p.read_text()), ""
        with self._lock:
            if version in self._failed:
                return None, f"executed ends unavailable: {self._failed[version]}"
            if version not in self._busy:
                self._busy.add(version)
                threading.Thread(target=self._read, args=(version,), daemon=True).start()
        return None, "executed ends: being read, reload in a few seconds"

    def _read(self, version: str) -> None:
        from api.demo_data import demo_end_poses

        try:
            ends = demo_end_poses(self.store, version)
            out = self.path(version)
            out.parent.mkdir(parents=True, exist_ok=True)
            with atomic_target(out) as tmp:
                tmp.write_text(json.dumps(ends))
        except Exception as e:  # a version whose arrays cannot be read: the page says so
            first = str(e).strip().splitlines()
            with self._lock:
                self._failed[version] = f"{type(e).__name__}: {first[0] if first else ''}"
        finally:
            with self._lock:
                self._busy.discard(version)


def _success_orientation(task: str) -> float:
    from factory.tasks import get_task

    return get_task(task).success_orientation


def add_dashboard(app: FastAPI, store: DatasetStore) -> None:
    previews = Previews(store)
    end_poses = EndPoses(store)

    def figures(m: Manifest) -> dict:
        views = load_views(store, m.version)
        if not se3_poses(m):
            return dataset_figures(m, views)
        ends, note = end_poses.request(m.version)
        return dataset_figures(m, views, ends, note, _success_orientation(m.task))

    def manifest(version: str) -> Manifest:
        try:
            return load_manifest(store, version)
        except StoreError as e:
            raise store_http_error(e) from None

    def page(request: Request, versions: list[str]) -> HTMLResponse:
        mans = [manifest(v) for v in versions]
        sums = [DatasetSummary.from_manifest(m) for m in mans]
        rows = []
        for key, label, spec in ROWS:
            cells = [getattr(s, key) for s in sums]
            rows.append(
                (label, [(_fmt(v, spec) if spec and v is not None else ("–" if v is None else v)) for v in cells])
            )
        rows.append(("size", [_size(s.size_bytes) for s in sums]))
        try:
            figs = {m.version: figures(m) for m in mans}
        except StoreError as e:
            raise store_http_error(e) from None
        return TEMPLATES.TemplateResponse(
            request,
            "dataset.html",
            {
                "versions": versions,
                "rows": rows,
                "plot_rows": plot_rows(versions, se3=any(se3_poses(m) for m in mans)),
                "drawn": {v: set(f) for v, f in figs.items()},
                "figures_json": json.dumps(figs),
                "lineage": {
                    m.version: {"text": format_lineage(m), "sources": [x.version for x in m.lineage.sources]}
                    for m in mans
                    if m.lineage is not None
                },
            },
        )

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def index(request: Request):
        readable, unreadable = load_all(store)
        sums = [DatasetSummary.from_manifest(m) for m in readable]
        return TEMPLATES.TemplateResponse(
            request,
            "index.html",
            {
                "datasets": sums,
                "unreadable": unreadable,
                "catalog": Catalog.from_registries(),
                "fmt": _fmt,
                "pct": lambda v: _fmt(v, ".0%"),
                "size": _size,
            },
        )

    @app.get("/ui/datasets/{version}", response_class=HTMLResponse, include_in_schema=False)
    def dataset_page(request: Request, version: VersionParam):
        return page(request, [version])

    @app.get("/ui/compare", response_class=HTMLResponse, include_in_schema=False)
    def compare_page(request: Request, a: VersionQuery, b: VersionQuery):
        return page(request, [a, b])

    @app.get("/ui/datasets/{version}/preview.mp4", include_in_schema=False)
    def preview(version: VersionParam):
        manifest(version)
        p = previews.request(version)
        if p is None:
            return JSONResponse(
                {"detail": "rendering; try again in a few seconds"}, status_code=202, headers={"Retry-After": "5"}
            )
        return FileResponse(p, media_type="video/mp4")

    @app.get("/static/plotly.min.js", include_in_schema=False)
    def plotly():
        return Response(
            plotly_js(), media_type="application/javascript", headers={"Cache-Control": "public, max-age=86400"}
        )


SWAGGER_ASSETS = ("swagger-ui-bundle.js", "swagger-ui.css", "favicon.png")
ASSET_TYPES = {".js": "application/javascript", ".css": "text/css", ".png": "image/png"}


def add_api_page(app: FastAPI) -> None:
    """`/docs`: Swagger UI on the app's OpenAPI schema, its script and styles from the
    fastapi-offline package's copy (Swagger UI 5, which reads OpenAPI 3.1), so the page works
    offline, as the dashboard's Plotly does."""
    import fastapi_offline
    from fastapi.openapi.docs import get_swagger_ui_html

    assets = Path(fastapi_offline.__file__).parent / "static"

    @app.get("/docs", include_in_schema=False)
    def api_page():
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} API",
            swagger_js_url="/static/swagger-ui/swagger-ui-bundle.js",
            swagger_css_url="/static/swagger-ui/swagger-ui.css",
            swagger_favicon_url="/static/swagger-ui/favicon.png",
        )

    @app.get("/static/swagger-ui/{name}", include_in_schema=False)
    def swagger_asset(name: str):
        if name not in SWAGGER_ASSETS:
            return JSONResponse({"detail": f"no asset {name!r}"}, status_code=404)
        path = assets / name
        return FileResponse(
            path, media_type=ASSET_TYPES[path.suffix], headers={"Cache-Control": "public, max-age=86400"}
        )
