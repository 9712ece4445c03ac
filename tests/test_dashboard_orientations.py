"""The dashboard page of an SE(3) version (AllegroHand) shows where the object's orientations went:
the goals' and the executed ends' z axes on equal-area hemispheres, and the final orientation
errors; an IiwaBimanual page has neither."""

import json
import shutil
import time

import numpy as np
from fastapi.testclient import TestClient
from scipy.spatial.transform import Rotation
from shared_artefacts import copy_version

from api.app import create_app
from api.demo_data import demo_clips
from api.figures import equal_area, up_axes
from factory.tasks import get_task


def figures(page: str) -> dict:
    return json.loads(page.split("const FIGURES = ", 1)[1].split(";\n", 1)[0])


def pose(rot: Rotation) -> list[float]:
    return [0.0, 0.0, 0.1, *rot.as_quat()]  # xyzw


def test_up_axes_on_equal_area_hemispheres():
    rots = [
        Rotation.identity(),
        Rotation.from_euler("x", 90, degrees=True),
        Rotation.from_euler("y", 180, degrees=True),
    ]
    u = up_axes([pose(r) for r in rots])
    assert np.allclose(u, [[0, 0, 1], [0, -1, 0], [0, 0, -1]], atol=1e-9)
    px, py, upper = equal_area(u)
    assert np.allclose([px[0], py[0]], 0) and np.allclose([px[1], py[1]], [0, -1]) and np.allclose([px[2], py[2]], 0)
    assert upper.tolist() == [True, True, False]
    # Equal area: a cap of half-angle t covers 2 pi (1 - cos t) of the sphere's 4 pi, and its rim
    # lies at the radius whose disc holds that share of the two discs' area (2 pi).
    t = np.radians(50)
    r = np.hypot(*equal_area(np.array([[np.sin(t), 0.0, np.cos(t)]]))[:2])
    assert np.isclose(np.pi * r[0] ** 2 / (2 * np.pi), 2 * np.pi * (1 - np.cos(t)) / (4 * np.pi))


def test_a_hand_page_shows_orientations_and_a_planar_page_does_not(tiny_hand_dataset, tiny_dataset, tmp_path):
    store, v = tiny_hand_dataset
    home = copy_version(store, v, tmp_path / "hand").home
    client = TestClient(create_app(home))  # no lifespan: the dashboard needs no Ray
    page = client.get(f"/ui/datasets/{v}").text
    assert 'data-plot="orientations"' in page and 'data-plot="orientation_error"' in page
    man = store.manifest(v)
    fig = figures(page)[v]
    assert sum(len(t["x"]) for t in fig["orientations"]["data"] if t.get("name") == "goal") == man["num_demos"]
    # The histogram holds each demo's final orientation error, in degrees.
    errs = [d["orientation_error"] for d in man["demos"]]
    assert np.allclose(fig["orientation_error"]["data"][0]["x"], np.degrees(errs), atol=1e-3)
    # The ends are read from the arrays in the background (a page request reads none), then shown.
    cache = home / "previews" / f"{v}-end-poses.json"
    deadline = time.monotonic() + 30
    while not cache.exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    fig = figures(client.get(f"/ui/datasets/{v}").text)[v]["orientations"]
    ends = [t for t in fig["data"] if t.get("name", "").startswith("executed end")]
    assert sum(len(t["x"]) for t in ends) == man["num_demos"], fig["layout"]["title"]
    # Each end is the last executed pose of the demo, and its error is the manifest's.
    task = get_task(man["task"])
    end_poses = json.loads(cache.read_text())
    for i, d in enumerate(man["demos"]):
        executed, _ = demo_clips(store, v, i)
        assert np.allclose(end_poses[i], executed.object_pose[-1], atol=1e-5)
        assert np.isclose(
            task.pose_errors(np.asarray(end_poses[i]), np.asarray(d["goal"]))[1], d["orientation_error"], atol=1e-3
        )

    # A copy without arrays: the page still answers, saying the ends cannot be read.
    bare = copy_version(store, v, tmp_path / "bare").home
    for group in ("data", "meta", "plan"):
        target = bare / "datasets" / v / group
        for p in [target, *target.rglob("*")]:
            p.chmod(0o755 if p.is_dir() else 0o644)
        shutil.rmtree(target)
    client = TestClient(create_app(bare))
    deadline = time.monotonic() + 30
    while True:
        r = client.get(f"/ui/datasets/{v}")
        assert r.status_code == 200
        title = figures(r.text)[v]["orientations"]["layout"]["title"]["text"]
        if "unavailable" in title or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert "executed ends unavailable" in title

    # IiwaBimanual: planar poses, no orientation plots.
    store, v = tiny_dataset
    home = copy_version(store, v, tmp_path / "iiwa").home
    page = TestClient(create_app(home)).get(f"/ui/datasets/{v}").text
    assert (
        'data-plot="examples"' in page
        and 'data-plot="orientations"' not in page
        and "orientation_error" not in figures(page)[v]
    )
    assert not (home / "previews").exists()  # and nothing read in the background
