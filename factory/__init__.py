"""contact-factory's core, in five parts from the bottom up: contact (scene, URDF, kinematics and the
smoothed contact model), tasks, planning, sim (MuJoCo execution, demos, renders, evaluation) and
data (the store and its backends, exports, views, entropy, provenance); a part imports only those
below it. The core imports nothing from the packages above it (workers, trainer, api, deploy); see
docs/architecture.md.
"""

import os

# Offscreen rendering on a headless machine: EGL, chosen before anything imports mujoco (every
# module that does is in this package, so this runs first; a user's own MUJOCO_GL wins).
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
