"""What a benchmark says about the machine it ran on: the load average at its start and end, so
that a slow figure from a busy machine is never read as a regression of the code."""

from __future__ import annotations

import os


def load(out: dict, when: str) -> None:
    """Print the 1, 5 and 15 minute load averages and the core count; record the 1-minute one
    as out["load_<when>"] (the benchmark's JSON)."""
    one, five, fifteen = os.getloadavg()
    print(f"load average at {when}: {one:.2f} {five:.2f} {fifteen:.2f} ({os.cpu_count()} cores)", flush=True)
    out[f"load_{when}"] = round(one, 2)
