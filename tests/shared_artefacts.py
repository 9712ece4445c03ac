"""Artefacts that many tests read (a tiny dataset, a tiny checkpoint), made once per test run; a
pytest plugin (tests/conftest.py loads it) with the `shared` fixture, the guard that runs around
every test and the report hook.

The pytest-xdist processes of one run share a folder: the first process to ask for an artefact
builds it under a file lock, the others wait for it and read the result. Each artefact is a
folder plus a small JSON value (a version name, a file name inside the folder).

- A build that fails is recorded beside the artefact: the test that built it shows the error with
  its traceback, and every later test that asks for it, in any process, fails with one line that
  names the artefact and the error.
- The folder's files are hashed when it is made, and again after every test that ran while it
  was handed out. A test during which an artefact changed fails at its teardown, naming it and
  the paths that changed; every later test that uses a shared artefact fails before it runs.
  Tests that change data work on a copy (copy_version()).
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


def tree_digest(folder: Path) -> dict[str, str]:
    """{relative path: sha256 of its bytes} for every file under `folder`."""
    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def tree_changes(before: dict[str, str], after: dict[str, str]) -> list[str]:
    """The paths added, removed or changed between two tree_digest()s, each with what happened."""
    return [
        f"{path} {'added' if path not in before else 'removed' if path not in after else 'changed'}"
        for path in sorted(before.keys() | after.keys())
        if before.get(path) != after.get(path)
    ]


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
        self.handed: dict[str, dict[str, str]] = {}  # name -> tree_digest, for those this process handed out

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
            if marker.exists() or not (changes := tree_changes(digest, tree_digest(self.root / name))):
                continue
            # (With two test processes the change may come from the test running in the other one:
            # the paths tell which.)
            what = ", ".join(changes[:3]) + (f" and {len(changes) - 3} more" if len(changes) > 3 else "")
            _write_atomic(marker, f"{name}: {what} (seen after {nodeid})")
            pytest.fail(
                f"the shared artefact {name} changed while this test ran ({what}): a test that changes "
                "shared data must work on a copy (copy_version)",
                pytrace=False,
            )


def copy_version(store, version: str, dst: Path):
    """A new home at `dst` holding a copy of one published version of `store`: for tests that
    add versions or change files."""
    from factory.data.store import Store

    shutil.copytree(store.path(version), Path(dst) / "datasets" / version)
    return Store(dst)


# --- the plugin -----------------------------------------------------------------------------
@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):
    """A shared artefact that failed to build shows its error once: the first test that asked
    for it reports the traceback, every later one a line (pytest re-raises a session fixture's
    cached exception in each test that uses it)."""
    report = yield
    if call.excinfo is not None and call.excinfo.errisinstance(SharedBuildFailed):
        exc = call.excinfo.value
        if exc.shown_at is None:
            exc.shown_at = item.nodeid
        else:
            report.longrepr = f"{exc} (traceback shown at {exc.shown_at})"
    return report


@pytest.fixture(scope="session")
def shared(tmp_path_factory) -> SharedArtefacts:
    """This run's shared artefacts: in a folder that every pytest-xdist process of the run sees
    (beside their own temp folders)."""
    base = tmp_path_factory.getbasetemp()
    root = base.parent / "shared" if os.environ.get("PYTEST_XDIST_WORKER") else base / "shared"
    return SharedArtefacts(root)


@pytest.fixture(autouse=True)
def _shared_artefacts_unchanged(shared, request):
    """Around every test: before it, a test that uses shared data fails if an earlier test changed
    it; after it, any change to an artefact this process handed out fails the test."""
    shared.check_before(request.fixturenames)
    yield
    shared.check_after(request.node.nodeid)
