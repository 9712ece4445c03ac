"""The argument parser every command-line tool here uses."""

from __future__ import annotations

import argparse


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit status 2, the same in every tool."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")
