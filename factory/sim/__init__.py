"""Execution in MuJoCo: the simulated world, chunked rollouts of plans, demo attempts, renders and
closed-loop evaluation. Imports planning, tasks and contact, never data."""
