"""Artefacts that many tests read (a tiny dataset, a tiny checkpoint), made once per test run.

The pytest-xdist processes of one run share a folder: the first process to ask for an artefact
builds it under a file lock, the others wait for it and read the result. Each artefact is a
folder plus a small JSON value (a version name, a file name inside the folder).

- A build that fails is recorded beside the artefact: the test that built it shows the error with
  its traceback, and every later test that asks for it, in any process, fails with one line that
  names the artefact and the error.
- The folder's files are hashed when it is made, and again after every test that ran while it
  was handed out. A test during which an artefact changed fails at its teardown, naming it; every
  later test that uses a shared artefact fails before it runs. Tests that change data work on a
  copy (copy_version()).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
from filelock import FileLock

# The fixtures that hand out shared artefacts: a test whose fixtures include one of these reads
# shared data.
SHARED_FIXTURES = frozenset({"shared_job", "tiny_dataset", "tiny_hand_dataset", "tiny_checkpoint", "hand_checkpoint"})


class SharedBuildFailed(Exception):
    """A shared artefact could not be made (the message names it and the first line of the error).
    `shown_at`: the test whose report holds the full error, once one does."""

    def __init__(self, message: str, shown_at: str | None = None):
        super().__init__(message)
        self.shown_at = shown_at


def tree_digest(folder: Path) -> str:
    """sha256 over every file's relative path and bytes under `folder`."""
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(folder).as_posix().encode() + b"\0")
            h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}"


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    tmp.write_text(text)
    tmp.replace(path)


class SharedArtefacts:
    def __init__(self, root: Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.handed: dict[str, str] = {}  # name -> digest, for the artefacts this process handed out

    def _marker(self, name: str, kind: str) -> Path:
        return self.root / f"{name}.{kind}"

    def get(self, name: str, build: Callable[[Path], str]) -> tuple[Path, str]:
        """(folder, value) of artefact `name`; `build(folder)` makes it and returns its value."""
        folder = self.root / name
        with FileLock(str(self._marker(name, "lock"))):
            failed = self._marker(name, "failed")
            if failed.exists():
                raise SharedBuildFailed(failed.read_text(), shown_at="the test that built it")
            record_path = self._marker(name, "json")
            if not record_path.exists():
                shutil.rmtree(folder, ignore_errors=True)  # a build that a killed process left half-done
                folder.mkdir()
                try:
                    value = build(folder)
                except BaseException as e:
                    message = f"the shared artefact {name!r} failed to build: {_first_line(e)}"
                    _write_atomic(failed, message)
                    raise SharedBuildFailed(message) from e
                _write_atomic(record_path, json.dumps({"value": value, "digest": tree_digest(folder)}))
            record = json.loads(record_path.read_text())
        self.handed[name] = record["digest"]
        return folder, record["value"]

    def changed(self) -> list[str]:
        """What the markers say: one line per artefact a test changed, naming that test."""
        return sorted(p.read_text() for p in self.root.glob("*.changed"))

    def check_before(self, fixturenames) -> None:
        if SHARED_FIXTURES.isdisjoint(fixturenames):
            return
        if changed := self.changed():
            pytest.fail("shared data changed by an earlier test: " + "; ".join(changed), pytrace=False)

    def check_after(self, nodeid: str) -> None:
        for name, digest in self.handed.items():
            marker = self._marker(name, "changed")
            if marker.exists() or tree_digest(self.root / name) == digest:
                continue
            _write_atomic(marker, f"{name} (changed during {nodeid})")
            pytest.fail(
                f"the shared artefact {name} changed during this test: copy it (copy_version) to change it",
                pytrace=False,
            )


def copy_version(store, version: str, dst: Path):
    """A new home at `dst` holding a copy of one published version of `store`: for tests that
    add versions or change files."""
    from factory.data.store import Store

    shutil.copytree(store.path(version), Path(dst) / "datasets" / version)
    return Store(dst)
