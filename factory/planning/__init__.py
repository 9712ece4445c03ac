"""Planners over the smoothed contact model: PlanContact, SampleGrasp, transits, Greedy, Contact-RRT."""
