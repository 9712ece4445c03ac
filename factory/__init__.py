"""contact-factory's core: scenes, tasks, contact model, planners, MuJoCo execution, evaluation, entropy, store.

It imports nothing from the packages above it (workers, trainer, api, deploy); see docs/architecture.md.
"""

import os

# Offscreen rendering on a headless machine: EGL, chosen before anything imports mujoco (every
# module that does is in this package, so this runs first; a user's own MUJOCO_GL wins).
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
