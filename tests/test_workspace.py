"""The paper's 0.6 m cylinder fits the reference arm placement (bases at y = +-0.406 m)."""

import numpy as np


def test_both_arms_can_touch_the_cylinder_across_the_initial_box(cm, task):
    rng = np.random.default_rng(0)
    lo, hi = cm.lower, cm.upper
    cx, cy = task.init_center
    sx, sy = task.init_size / 2
    poses = [task.goal] + [np.array([cx + a * sx, cy + b * sy, 0.0]) for a in (-1, 1) for b in (-1, 1)]
    robot_of = cm.pm.spheres.robot
    for pose in poses:
        near = [False, False]
        free = 0
        for _ in range(1500):
            q = np.concatenate([pose, rng.uniform(lo, hi)])
            c = cm.detect(q)
            if len(c) and c.phi.min() <= 0.0:
                continue
            free += 1
            obj = c.b < 0
            for arm in (0, 1):
                sel = obj & (robot_of[c.a] == arm)
                near[arm] |= bool(sel.any() and c.phi[sel].min() < 0.02)
        assert free > 100, pose  # random collision-free robot configurations exist ...
        assert all(near), pose  # ... and each arm can come within 2 cm of the cylinder
