"""Planners over the smoothed contact model: PlanContact, SampleGrasp, transits, Greedy Search,
Contact-RRT and the roadmap. Imports tasks and contact, never sim or data: planning never runs the
simulator (the roadmap's library is built and checked in MuJoCo by factory.sim.primitives)."""
