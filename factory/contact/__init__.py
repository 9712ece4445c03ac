"""The model the planners think in: the scene description (robots, object, the URDF reader), the
planning model's kinematics (Pinocchio; for batches of collision checks, MuJoCo's kinematics
kernel over a model of the same joint tree, never the simulator's scene) and the smoothed
quasi-dynamic contact model (detection, exact QP step, barrier step with B and c). Imports only
the base modules (errors, se3), never a task, planner, simulator or store."""

from factory.contact.detection import Contacts, clearance, detect
from factory.contact.model import ContactModel, InvalidInput, SmoothedStepResult, StepResult
from factory.contact.solvers import SolverError

__all__ = [
    "Contacts",
    "ContactModel",
    "clearance",
    "InvalidInput",
    "SmoothedStepResult",
    "SolverError",
    "StepResult",
    "detect",
]
