"""The shape of the code base: registries, the typed and versioned manifest, the layer contracts
and the tools that keep the tree clean, and the bytes of a small job unchanged by all of it."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from factory.contact.scene import ContactParams
from factory.data.format import FORMAT_VERSION, MANIFEST, VIEWS, BadDocument, StoreError, UnreadableFormat
from factory.data.store import Store
from factory.planning.grasp import GraspConfig
from factory.planning.registry import PLANNERS
from factory.planning.transit import TransitConfig
from factory.registry import Registry, UnknownName
from factory.sim.evaluation import EvalConfig
from factory.sim.rollout import RolloutConfig
from factory.tasks import TASKS, get_task
from schemas.api import DatasetSummary
from schemas.job import JobSpec
from schemas.manifest import data_identity, identity_sha256, load_manifest, load_views, settings_of
from trainer.config import ModelConfig, TrainConfig

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = Path(__file__).parent / "data" / "golden_tiny_job.json"


# --- registries ------------------------------------------------------------------------------
def test_unknown_names_are_refused_with_the_known_ones():
    with pytest.raises(UnknownName, match="unknown task 'nope'; known tasks: iiwa_bimanual, allegro_hand_yaw, "):
        get_task("nope")
    with pytest.raises(UnknownName, match="known planners: greedy, rrt"):
        PLANNERS.get("prm")
    r: Registry[int] = Registry("widget")
    r.register("a", 1)
    with pytest.raises(ValueError, match="already registered"):
        r.register("a", 2)


def test_job_spec_and_cli_take_their_names_from_the_registries():
    assert JobSpec.model_json_schema()["properties"]["planner"]["enum"] == list(PLANNERS.names())
    assert JobSpec.model_json_schema()["properties"]["task"]["enum"] == list(TASKS.names())
    with pytest.raises(ValueError, match="known planners: greedy, rrt"):
        JobSpec(num_demos=1, planner="prm")
    out = subprocess.run([sys.executable, "-m", "api.cli", "plan", "--planner", "prm"], capture_output=True, text=True)
    assert (
        out.returncode == 2 and "invalid choice: 'prm'" in out.stderr and "greedy" in out.stderr and "rrt" in out.stderr
    )


def test_every_planner_has_default_settings_that_check_themselves():
    for name in PLANNERS:
        entry = PLANNERS.get(name)
        cfg = entry.config()
        assert entry.config(cfg) is cfg
        bad = {"rrt": {"max_nodes": 0}, "greedy": {"max_grasps": 0}, "roadmap": {"recenter": (0.0, 0.08)}}[name]
        with pytest.raises(ValueError):
            type(cfg)(**bad)


# --- the manifest ----------------------------------------------------------------------------
def test_published_manifest_is_typed_and_round_trips(tiny_dataset):
    store, v = tiny_dataset
    raw = store.manifest(v)
    man = load_manifest(store, v)
    assert man.format_version == FORMAT_VERSION and man.version == v
    assert man.model_dump(mode="json") == raw  # nothing lost or added by the typed model
    assert man.planner_config() == PLANNERS.get("greedy").config()
    assert man.config.rollout.execution == man.execution == "closed-loop"
    # The dashboard's views are their own hashed document, not part of the manifest.
    assert VIEWS in man.files and "curves" not in json.dumps(raw["demos"])
    views = load_views(store, v)
    assert [c.demo for c in views.curves] == list(range(man.num_demos))
    assert DatasetSummary.from_manifest(man).demos == man.num_demos


def test_settings_and_the_task_are_part_of_the_data_identity(task):
    import dataclasses

    spec = JobSpec(num_demos=2)
    base = settings_of(task, "greedy", "closed-loop")
    changed = base.model_copy(update={"planner": {**base.planner, "grasp_candidates": 3}})
    moved_goal = dataclasses.replace(task, goal=task.goal + [0.0, 0.0, 0.1])

    def sha(settings, t=task):
        return identity_sha256(data_identity(spec, settings, t))

    assert sha(base) == sha(settings_of(get_task("iiwa_bimanual"), "greedy", "closed-loop"), get_task("iiwa_bimanual"))
    assert sha(base) != sha(changed) and sha(base) != sha(base, moved_goal)


def test_a_job_refuses_to_resume_staging_made_with_other_settings(ray_info, tmp_path):
    from workers.errors import StaleStaging
    from workers.job import run_job

    store = Store(tmp_path)
    shards = tmp_path / "staging" / "job-000000000001" / "shards"
    shards.mkdir(parents=True)
    (shards / "shard-000000.npz").write_bytes(b"from an older factory")
    with pytest.raises(StaleStaging, match="no identity.json"):
        run_job(JobSpec(num_demos=1, shard_size=1, workers=1), store.home, job_id="job-000000000001")
    (shards.parent / "identity.json").write_text(json.dumps({"seed": 99}))
    with pytest.raises(StaleStaging, match="different job spec, settings or task"):
        run_job(JobSpec(num_demos=1, shard_size=1, workers=1), store.home, job_id="job-000000000001")
    assert (shards / "shard-000000.npz").read_bytes() == b"from an older factory"  # left as it was


def _copy_version(store: Store, v: str, tmp_path: Path, edit) -> Store:
    """A copy of the store whose manifest (and group attributes) `edit` has changed."""
    home = tmp_path / "home"
    shutil.copytree(store.home / "datasets", home / "datasets")
    for p in [*(home / "datasets").rglob("*")]:
        p.chmod(0o755 if p.is_dir() else 0o644)
    path = home / "datasets" / v / MANIFEST
    man = json.loads(path.read_text())
    edit(man)
    path.write_text(json.dumps(man))
    return Store(home)


@pytest.mark.parametrize("fmt", [1, FORMAT_VERSION + 1])
def test_other_manifest_formats_are_refused_everywhere(tiny_dataset, ray_info, tmp_path, fmt):
    store, v = tiny_dataset
    other = _copy_version(store, v, tmp_path, lambda m: m.update(format_version=fmt))
    with pytest.raises(
        UnreadableFormat, match=f"manifest format {fmt}; this contact-factory reads format {FORMAT_VERSION}"
    ):
        other.manifest(v)
    from trainer.data import load_version

    with pytest.raises(StoreError, match="reads format"):
        load_version(other, v)
    out = subprocess.run(
        [sys.executable, "-m", "api.cli", "datasets", "show", v, "--home", str(other.home)],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2 and "reads format" in out.stderr and "Traceback" not in out.stderr
    from api.app import create_app

    with TestClient(create_app(other.home, max_running=0)) as client:
        r = client.get(f"/datasets/{v}")
        assert r.status_code == 409 and "reads format" in r.json()["detail"]
        # Lists and the dashboard still work, naming the version they cannot read.
        listed = client.get("/datasets").json()
        assert listed["datasets"] == [] and "reads format" in listed["unreadable"][v]
        page = client.get("/")
        assert page.status_code == 200 and "Not readable here" in page.text
    out = subprocess.run(
        [sys.executable, "-m", "api.cli", "datasets", "list", "--home", str(other.home)], capture_output=True, text=True
    )
    assert out.returncode == 0 and "reads format" in out.stderr


def test_the_catalog_lists_the_registries(ray_info, tmp_path):
    from api.app import create_app

    with TestClient(create_app(tmp_path, max_running=0)) as client:
        cat = client.get("/catalog").json()
        assert [t["name"] for t in cat["tasks"]] == list(TASKS.names())
        assert [p["name"] for p in cat["planners"]] == list(PLANNERS.names()) and all(
            p["summary"] for p in cat["planners"]
        )
        assert {t["name"]: t["planners"] for t in cat["tasks"]}["allegro_hand_yaw"] == ["greedy", "rrt", "roadmap"]
        page = client.get("/").text
        assert '<code title="Greedy Search' in page and "allegro_hand_hard</code> (roadmap)" in page


def test_a_manifest_that_does_not_fit_the_schema_is_one_clear_error(tiny_dataset, tmp_path):
    store, v = tiny_dataset
    other = _copy_version(store, v, tmp_path, lambda m: m["rates"].pop("accepted"))
    with pytest.raises(StoreError, match=r"manifest.json does not fit its schema .*rates.accepted"):
        load_manifest(other, v)


def test_a_damaged_manifest_or_views_document_is_a_clear_error_not_a_crash(tiny_dataset, ray_info, tmp_path):
    from api.app import create_app

    store, v = tiny_dataset
    other = _copy_version(store, v, tmp_path, lambda m: None)
    (other.path(v) / VIEWS).write_text('{"curves": [], "examples": [], "extra": 1}')
    with TestClient(create_app(other.home, max_running=0)) as client:
        assert client.get(f"/datasets/{v}").status_code == 200
        r = client.get(f"/datasets/{v}/views")
        assert r.status_code == 409 and "views.json does not fit its schema" in r.json()["detail"]
        assert client.get(f"/ui/datasets/{v}").status_code == 409
    (other.path(v) / MANIFEST).write_text('{"format_version": 2, "trunc')
    out = subprocess.run(
        [sys.executable, "-m", "api.cli", "datasets", "show", v, "--home", str(other.home)],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2 and "manifest.json is unreadable" in out.stderr and "Traceback" not in out.stderr
    out = subprocess.run(
        [sys.executable, "-m", "api.cli", "datasets", "list", "--home", str(other.home)], capture_output=True, text=True
    )
    assert out.returncode == 0 and "manifest.json is unreadable" in out.stderr


def test_a_changed_views_document_fails_verification(tiny_dataset, tmp_path):
    store, v = tiny_dataset
    other = _copy_version(store, v, tmp_path, lambda m: None)
    views = other.path(v) / VIEWS
    views.chmod(0o644)
    views.write_text(views.read_text().replace('"demo": 0', '"demo": 7', 1))
    assert f"{VIEWS}: sha256 mismatch" in other.verify(v)


def _lying_copy(store: Store, v: str, tmp_path: Path, edit) -> Store:
    """A copy whose manifest and group attributes both say what `edit` makes them say (the file
    hashes still match: only the counts can tell)."""
    other = _copy_version(store, v, tmp_path, edit)
    root = other.path(v)
    man = json.loads((root / MANIFEST).read_text())
    meta = json.loads((root / "zarr.json").read_text())
    meta["attributes"] = {k: x for k, x in man.items() if k != "files"}
    (root / "zarr.json").write_text(json.dumps(meta))
    return other


def test_verify_checks_the_manifest_counts_against_the_arrays(tiny_dataset, tmp_path):
    store, v = tiny_dataset
    assert store.verify(v) == []
    n = store.manifest(v)["num_demos"]
    # One demo more than the arrays hold: what a demo published without data looked like.
    more = _lying_copy(store, v, tmp_path / "a", lambda m: m.update(num_demos=n + 1, demos=m["demos"] + m["demos"][:1]))
    problems = more.verify(v)
    assert f"meta/episode_demo: demos [{n}] have no episodes" in problems
    assert f"meta/demo_seed: {n} rows for num_demos {n + 1}" in problems
    # The per-demo readers name the problem instead of crashing on the demo without episodes.
    from api.demo_data import demo_span

    with pytest.raises(BadDocument, match=f"demo {n} has no episodes"):
        demo_span(more.open(v), n)
    steps = store.manifest(v)["num_steps"]
    fewer = _lying_copy(store, v, tmp_path / "b", lambda m: m.update(num_steps=steps - 1))
    assert f"meta/episode_ends: {steps} steps for num_steps {steps - 1}" in fewer.verify(v)


# --- same seeds, same bytes ------------------------------------------------------------------
def test_the_tiny_job_publishes_the_recorded_bytes(tiny_dataset, recorded_here):
    """The array files of JobSpec(num_demos=2, seed=3, shard_size=1) against their sha256 as
    recorded in tests/data/golden_tiny_job.json (the commit it names). Floating-point results
    may differ with another CPU's vector units or other library versions, so the check runs
    where those match the recording."""
    golden = json.loads(GOLDEN.read_text())
    store, v = tiny_dataset
    man = load_manifest(store, v)
    numeric = ("numpy", "mujoco", "pin", "coal", "proxsuite", "scipy")
    recorded_here(golden["recorded_with"], {k: man.packages.get(k) for k in numeric})
    assert man.job.num_demos == golden["spec"]["num_demos"] and man.job.seed == golden["spec"]["seed"]
    assert {k: man.files[k] for k in golden["files"]} == golden["files"]


# --- layers and tools ------------------------------------------------------------------------
def _tool(name: str) -> str:
    path = Path(sys.executable).parent / name
    if not path.exists():
        pytest.fail(f"{name} is not installed next to {sys.executable}: run `make install`")
    return str(path)


@pytest.mark.parametrize(
    "cmd",
    [
        ["lint-imports"],
        ["ruff", "check", "."],
        ["ruff", "format", "--check", "."],
        ["mypy"],
    ],
    ids=["import-linter", "ruff-check", "ruff-format", "mypy"],
)
def test_the_tree_is_clean(cmd):
    out = subprocess.run([_tool(cmd[0]), *cmd[1:]], cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]


@pytest.mark.parametrize(
    ("module", "line", "expected"),
    [
        ("factory/data/store.py", "from workers.job import run_job", "factory.data.store -> workers.job"),
        (
            "factory/planning/greedy.py",
            "from factory.sim.rollout import rollout_plan",
            "factory.planning.greedy -> factory.sim.rollout",
        ),
        (
            "factory/tasks/allegro_hand.py",
            "from factory.planning.greedy import GreedyConfig",
            "factory.tasks.allegro_hand -> factory.planning.greedy",
        ),
        ("factory/data/bucket.py", "from factory.data.store import Store", "No cycles are allowed in factory.data"),
    ],
    ids=["core-imports-the-service", "planning-runs-the-simulator", "task-imports-a-planner", "store-circle"],
)
def test_the_contracts_catch_an_import_across_a_boundary(tmp_path, module, line, expected):
    """import-linter really checks: a copy of the tree with one bad import breaks a contract (the
    layers between packages, the parts of the core, and the circle store <-> bucket)."""
    tree = tmp_path / "tree"
    for pkg in ("factory", "schemas", "cluster", "workers", "trainer", "api", "deploy"):
        shutil.copytree(ROOT / pkg, tree / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tree / "pyproject.toml")
    bad = tree / module
    bad.write_text(bad.read_text() + f"\n{line}  # noqa\n")
    out = subprocess.run(
        [_tool("lint-imports")],
        cwd=tree,
        capture_output=True,
        text=True,
        timeout=600,
        env={"PATH": str(Path(sys.executable).parent), "PYTHONPATH": str(tree)},
    )
    assert out.returncode != 0 and expected in out.stdout, out.stdout[-3000:]


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: RolloutConfig(v_contact=0), "v_contact"),
        (lambda: ContactParams(kappa=-1), "kappa"),
        (lambda: GraspConfig(min_gap=0.1), "min_gap"),
        (
            lambda: TransitConfig(retreats=(1.5,)),
            "retreats",
        ),
        (lambda: EvalConfig(time_limit=0), "time_limit"),
        (lambda: ModelConfig(kernel_size=4), "kernel_size"),
        (
            lambda: TrainConfig(action_horizon=30),
            "action_horizon",
        ),
    ],
)
def test_settings_refuse_values_outside_their_constraints(make, field):
    with pytest.raises(ValueError, match=field):
        make()
