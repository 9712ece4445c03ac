"""Videos that show the task: the object's orientation marker, the goal ghost, the overlay, and
`factory datasets render` of a published demo (executed beside planned)."""

import subprocess
import sys

import imageio.v2 as imageio
import mujoco
import numpy as np

from factory.sim.mujoco_model import build_mujoco_world
from factory.sim.render import Clip, _frames
from factory.tasks import get_task


def frame(task, pose, goal=None):
    q = np.zeros(len(task.scene.joint_names()))
    return next(_frames(task, [Clip(np.asarray(pose, float)[None], q[None], (1,), goal)], 320, 240)).astype(int)


def test_the_marker_shows_the_cylinder_yaw():
    # A cylinder looks the same at every yaw: only the marker on its top face tells them apart.
    task = get_task("iiwa_bimanual")
    goal = np.array([0.6, 0.3, 0.0])
    a, b = frame(task, [0.6, -0.1, 0.0], goal), frame(task, [0.6, -0.1, np.pi / 2], goal)
    changed = np.abs(a - b).sum(axis=2) > 30
    assert changed.sum() > 100, changed.sum()
    assert np.array_equal(a, frame(task, [0.6, -0.1, 0.0], goal))  # the same state renders the same
    # Without the render-only geoms (the simulated model), the two yaws look identical.
    plain = build_mujoco_world(task.scene)
    cam = mujoco.MjvCamera()
    cam.lookat[:], cam.distance, cam.elevation = task.camera.lookat, task.camera.distance, task.camera.elevation
    shots = []
    with mujoco.Renderer(plain.model, 240, 320) as r:
        for yaw in (0.0, np.pi / 2):
            plain.set_plan_state(np.concatenate([[0.6, -0.1, yaw], np.zeros(6)]))
            r.update_scene(plain.data, camera=cam)
            shots.append(r.render().astype(int))
    assert np.abs(shots[0] - shots[1]).sum(axis=2).max() <= 30


def test_the_goal_ghost_moves_with_the_goal_and_the_simulation_never_sees_it():
    task = get_task("iiwa_bimanual")
    a = frame(task, [0.6, -0.1, 0.0], np.array([0.6, 0.3, 0.0]))
    b = frame(task, [0.6, -0.1, 0.0], np.array([0.45, 0.3, 0.0]))
    assert (np.abs(a - b).sum(axis=2) > 30).sum() > 100
    sim, shown = build_mujoco_world(task.scene).model, build_mujoco_world(task.scene, render=True).model
    assert mujoco.mj_name2id(sim, mujoco.mjtObj.mjOBJ_BODY, "goal_ghost") == -1
    extra = [g for g in range(shown.ngeom) if shown.geom_group[g] == 2]
    assert extra and all(shown.geom_contype[g] == 0 and shown.geom_conaffinity[g] == 0 for g in extra)
    assert sim.nbody == shown.nbody - 1 and sim.nq == shown.nq and sim.nu == shown.nu


def test_datasets_render_writes_executed_beside_planned(tiny_dataset, tmp_path):
    store, version = tiny_dataset
    out = tmp_path / "demo1.mp4"
    r = subprocess.run(
        [sys.executable, "-m", "api.cli", "datasets", "render", version, "--home", str(store.home)]
        + ["--demo", "1", "--out", str(out), "--width", "320", "--height", "240", "--stride", "8"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    frames = imageio.mimread(out, memtest=False)
    g = store.open(version)
    n = int((g["meta/episode_demo"][:] == 1).sum())  # chunks of demo 1
    assert n >= 1 and frames[0].shape == (240, 640, 3)  # two panels side by side
    demo_len = int(g["meta/episode_ends"][-1] - g["meta/episode_ends"][:][g["meta/episode_demo"][:] == 0][-1])
    assert len(frames) == -(-demo_len // 8)
    assert not np.array_equal(frames[0], frames[-1])  # the demo moves
    r = subprocess.run(
        [sys.executable, "-m", "api.cli", "datasets", "render", version, "--home", str(store.home)]
        + ["--demo", "99", "--out", str(tmp_path / "x.mp4")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "--demo 99" in r.stderr and not (tmp_path / "x.mp4").exists()
