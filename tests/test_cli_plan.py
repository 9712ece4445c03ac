"""`factory plan` on bad input: one line on stderr, exit status 2."""

import subprocess
import sys

import pytest


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--task", "nope"], "--task"),
        (["--planner", "astar"], "--planner"),
        (["--seed", "1.5"], "--seed"),
        (["--execution", "closed"], "--execution"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, needle):
    r = subprocess.run([sys.executable, "-m", "api.cli", "plan", *args], capture_output=True, text=True)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0]
    assert r.stdout == ""
