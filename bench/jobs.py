"""The `factory generate` command line the generation benchmarks run, one way for all of them."""

from __future__ import annotations

import sys

# Through api.cli's main rather than `-m api.cli`: commits older than the module's __main__ guard
# run it too (bench/history.py runs earlier commits from their worktrees).
RUN_CLI = "import sys; from api.cli import main; sys.exit(main())"


def generate_command(task: str, planner: str, num_demos: int, seed: int, workers: int, *extra: str) -> list[str]:
    """This interpreter running `factory generate` with these flags (and `extra` ones after them);
    the api package is the first one on sys.path: PYTHONPATH, or the working directory."""
    return [
        sys.executable,
        "-c",
        RUN_CLI,
        "generate",
        "--task",
        task,
        "--planner",
        planner,
        "--num-demos",
        str(num_demos),
        "--seed",
        str(seed),
        "--workers",
        str(workers),
        *extra,
    ]
