"""contact-factory's core: scenes, tasks, contact model, planners, MuJoCo execution, evaluation, entropy, store.

It imports nothing from the packages above it (workers, trainer, api, deploy); see docs/architecture.md.
"""

__version__ = "0.1.0"
