"""The smoothed quasi-dynamic contact model: detection, exact QP step, barrier step with B and c."""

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
