"""contact-factory: planner-generated demonstrations for contact-rich robot policies."""
__version__ = "0.1.0"
