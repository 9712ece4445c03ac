"""Pictures for docs: a strip of frames of a demo in one PNG (`factory plan --strip`), the renders'
lights (visual only) and the AllegroHand camera framed on the hand (docs/rendering.md)."""

import os
import subprocess
import sys

import imageio.v2 as imageio
import mujoco
import numpy as np
import pytest

from factory.sim.mujoco_model import build_mujoco_world
from factory.sim.render import STRIP_GAP, strip_samples, view_camera
from factory.tasks import get_task


def test_strip_samples_spread_over_the_demo():
    assert strip_samples(100, 4) == [0, 33, 66, 99]
    assert strip_samples(3, 8) == [0, 1, 2]  # a short clip: each sample once
    assert strip_samples(50, 1) == [0]
    with pytest.raises(ValueError):
        strip_samples(10, 0)


def test_plan_writes_a_strip_of_a_hand_demo(tmp_path):
    out = tmp_path / "strip.png"
    r = subprocess.run(
        [sys.executable, "-m", "api.cli", "plan", "--task", "allegro_hand_yaw", "--planner", "greedy"]
        + ["--seed", "1", "--json", "--strip", str(out), "--strip-frames", "4"],
        capture_output=True,
        text=True,
        env={**os.environ, "FACTORY_HOME": str(tmp_path / "home")},
    )
    assert r.returncode == 0, r.stderr
    assert "strip:" in r.stderr and "(4 frames)" in r.stderr  # --json keeps stdout for the summary
    img = imageio.imread(out)
    assert img.shape == (240, 4 * 320 + 3 * STRIP_GAP, 3)
    panels = [img[:, k * (320 + STRIP_GAP) : k * (320 + STRIP_GAP) + 320].astype(int) for k in range(4)]
    assert (img[:, 320 : 320 + STRIP_GAP] == 255).all()  # white between the frames
    for p in panels:
        assert p[60:].mean() > 60  # lit: the earlier renders averaged about 4 of 255
    # The demo moves: no two frames alike (below the overlay band, whose time differs anyway).
    for a in range(4):
        for b in range(a + 1, 4):
            assert (np.abs(panels[a][60:] - panels[b][60:]).sum(axis=2) > 30).sum() > 500, (a, b)


@pytest.mark.parametrize(
    "args, needle",
    [(["--strip", "strip.jpg"], "--strip"), (["--strip", "strip.png", "--strip-frames", "0"], "--strip-frames")],
)
def test_bad_strip_input_is_one_line_and_exit_2(args, needle, tmp_path):
    r = subprocess.run([sys.executable, "-m", "api.cli", "plan", *args], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and r.stdout == ""
    assert not list(tmp_path.iterdir())  # refused before planning: nothing written


def _foreground(task, width=320, height=240):
    """The fraction of a render of the resting cube on the open hand (or of the cylinder between
    the arms) that shows the robots and the object, and their bounding box's share of the frame."""
    world = build_mujoco_world(task.scene, render=True)
    if task.pose_size == 7:
        q = np.concatenate([task.init_pose, task.park])
    else:
        q = np.concatenate([[0.6, -0.1, 0.3], np.zeros(len(task.scene.joint_names()))])
    world.set_plan_state(q)
    ghost = mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_BODY, "goal_ghost")
    with mujoco.Renderer(world.model, height, width) as r:
        r.enable_segmentation_rendering()
        r.update_scene(world.data, camera=view_camera(task, world))
        ids = r.render()[..., 0]
    body = np.where(ids >= 0, world.model.geom_bodyid[np.clip(ids, 0, None)], -1)
    fg = (body > 0) & (body != ghost)  # not the world's geoms (table), not the goal ghost
    ys, xs = np.nonzero(fg)
    return fg.mean(), (xs.max() - xs.min()) / width, (ys.max() - ys.min()) / height


def test_the_hand_fills_the_frame_and_the_lights_are_render_only():
    share, w, h = _foreground(get_task("allegro_hand_yaw"))
    # The workspace framing gave 0.07 of the pixels and a box 0.38 x 0.44 of the frame.
    assert share > 0.15 and w > 0.6 and h > 0.6, (share, w, h)
    for name in ("iiwa_bimanual", "allegro_hand_yaw"):
        task = get_task(name)
        sim, shown = build_mujoco_world(task.scene).model, build_mujoco_world(task.scene, render=True).model
        assert sim.nlight == 0 and shown.nlight >= 2 and sim.ntex == 0
        assert sim.vis.headlight.ambient[0] < shown.vis.headlight.ambient[0]
        # Lights are seen only: the render model steps exactly as the simulated one.
        runs = []
        for render in (False, True):
            world = build_mujoco_world(task.scene, render=render)
            world.set_plan_state(
                np.concatenate(
                    [
                        task.sample_object_pose(np.random.default_rng(0)),
                        task.park if task.park is not None else np.zeros(len(world.actuators)),
                    ]
                )
            )
            lo, hi = world.model.actuator_ctrlrange[world.actuators].T
            world.data.ctrl[world.actuators] = lo + 0.3 * (hi - lo)
            for _ in range(200):
                mujoco.mj_step(world.model, world.data)
            runs.append(world.data.qpos.copy())
        assert np.array_equal(*runs)
    # IiwaBimanual keeps its workspace framing: the arms and the cylinder as before.
    share, w, h = _foreground(get_task("iiwa_bimanual"))
    assert 0.05 < share and 0.3 < w < 0.5 and 0.35 < h < 0.55, (share, w, h)
