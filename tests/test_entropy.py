"""The entropy measures on hand-made trajectories whose answers are known in closed form."""

import numpy as np
import pytest

from factory.data.entropy import (
    Grid,
    entropy_report,
    progress_histogram,
    regrasp_entropy,
    regrasp_events,
    shannon,
    velocity_counts,
)

GRID = Grid.covering([0.0, 0.0], [0.5, 0.5], 0.05)


def line(start, step, n, yaw_step=0.0):
    t = np.arange(n)[:, None]
    return np.hstack([np.asarray(start[:2]) + t * np.asarray(step), start[2] + t * yaw_step])


def test_grid_covers_the_task_bounds(task):
    g = Grid.covering(task.pose_lb, task.pose_ub)
    assert g.origin == pytest.approx((0.35, -0.35))
    assert g.shape == (10, 14)


def test_straight_line_has_zero_entropy_in_every_cell():
    # 0.001 m per sample along +x, constant yaw: every displacement points into sector 0.
    pose = line([0.0105, 0.26, 0.0], [0.001, 0.0], 400)
    lin, ang = velocity_counts(pose, 60, GRID)
    assert lin.sum() == 340 and lin[..., 0].sum() == 340
    assert ang[..., 1].sum() == 340  # no rotation
    rep = entropy_report(pose, [400], [0], [400], lambda p: 0.0, GRID, 60)
    assert rep["velocity_linear"]["mean"] == 0.0
    assert rep["velocity_angular"]["mean"] == 0.0
    # 0.05 m / 0.001 m per sample = 50 samples per cell: cells along the path have values.
    assert rep["velocity_linear"]["cells_with_data"] == 7
    assert rep["velocity_linear"]["grid"][0][0] is None  # untouched cell


def test_back_and_forth_gives_one_bit_spread_over_16_sectors():
    # Two demos through the same cell, one moving +x and one -x, 1 mm per step: each cell they both
    # cross holds equal counts in 2 of 16 sectors, H = log_16 2 = 0.25.
    fwd = line([0.1005, 0.26, 0.0], [0.001, 0.0], 400)
    bwd = line([0.4495, 0.26, 0.0], [-0.001, 0.0], 400)
    pose = np.vstack([fwd, bwd])
    rep = entropy_report(pose, [400, 800], [0, 1], [400, 800], lambda p: 0.0, GRID, 60)
    g = np.array([[np.nan if v is None else v for v in row] for row in rep["velocity_linear"]["grid"]])
    # Cell x in [0.20, 0.25): 50 samples of each demo, one sector each.
    assert g[4, 5] == pytest.approx(0.25)


def test_rotation_classes_and_deadband():
    pose = line([0.12, 0.12, 0.0], [0.0, 0.0], 100, yaw_step=0.01)  # 0.6 rad per 60 steps: CCW
    _, ang = velocity_counts(pose, 60, GRID)
    assert ang[..., 2].sum() == 40 and ang[..., :2].sum() == 0
    slow = line([0.12, 0.12, 0.0], [0.0, 0.0], 100, yaw_step=0.0005)  # 0.03 rad: inside the deadband
    _, ang = velocity_counts(slow, 60, GRID)
    assert ang[..., 1].sum() == 40
    # An even CW/CCW/none split over one cell has entropy exactly 1 in base 3.
    assert shannon(np.array([5, 5, 5]), 3) == pytest.approx(1.0)


def test_sparse_cells_have_no_value():
    pose = line([0.12, 0.12, 0.0], [0.0, 0.0], 64)  # 4 samples, below the minimum of 5
    rep = entropy_report(pose, [64], [0], [64], lambda p: 0.0, GRID, 60)
    assert rep["velocity_linear"]["mean"] is None and rep["velocity_linear"]["cells_with_data"] == 0


def test_progress_per_contact_segment_and_negative_fraction():
    # One demo, three chunks; the object moves toward x = 0 in the first two contact segments and
    # away in the third. D = |x| here, so progress is the decrease of x.
    pose = np.zeros((30, 3))
    pose[:, 0] = np.concatenate([np.linspace(0.3, 0.2, 10), np.linspace(0.2, 0.1, 10), np.linspace(0.1, 0.15, 10)])
    ends, cend = [10, 20, 30], [6, 15, 25]
    rep = entropy_report(pose, ends, [0, 0, 0], cend, lambda p: abs(p[0]), GRID, 60)
    v = rep["progress"]["values"]
    expected = [0.3 - pose[6, 0], pose[10, 0] - pose[15, 0], pose[20, 0] - pose[25, 0]]
    assert v == pytest.approx(expected, abs=1e-6)
    assert rep["progress"]["negative_fraction"] == pytest.approx(1 / 3)
    assert sum(rep["progress"]["counts"]) == 3


def test_progress_histogram_entropy():
    assert progress_histogram([0.05] * 10)["entropy"] == 0.0
    h = progress_histogram([0.01, 0.06, 0.11, 0.16])  # four different bins of 0.025
    assert h["entropy"] == pytest.approx(np.log(4) / np.log(40))


def test_regrasp_timing():
    # Two demos of 100 samples: demo 0 regrasps at sample 10 (interval 2), demo 1 at 10 and 50.
    assert np.flatnonzero(regrasp_events([10, 50], 100)).tolist() == [2, 12]
    rep = regrasp_entropy(np.bincount([2, 2, 12], minlength=25), 2)
    assert rep["p"][2] == 1.0 and rep["entropy"][2] == 0.0
    assert rep["p"][12] == 0.5 and rep["entropy"][12] == pytest.approx(1.0)
    assert rep["mean"] == pytest.approx(1 / 25)


def test_regrasps_are_found_between_contact_segments_only():
    # Chunk 0 is the approach (no contact); chunks 1 and 2 push then regrasp; chunk 3 pushes last
    # and retreats. Regrasps: at the ends of chunk 1's and chunk 2's contact parts only.
    pose = np.zeros((100, 3))
    ends = [10, 40, 70, 100]
    cend = [0 + 0, 30, 60, 90]  # chunk 0: contact_end = its start (no contact)
    rep = entropy_report(pose, ends, [0] * 4, cend, lambda p: 0.0, GRID, 60)
    p = np.array(rep["regrasp"]["p"])
    assert np.flatnonzero(p).tolist() == [int(25 * 30 / 100), int(25 * 60 / 100)]
    assert len(rep["progress"]["values"]) == 3
