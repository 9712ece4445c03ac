"""What every home of the store shares, whatever backs it (a local folder: factory.data.store; a
bucket: factory.data.bucket): the format's constants, its errors, the checks of a version's files
and counts, the fault-injection points, and the DatasetStore protocol both backends implement.
Both backends import this module; it imports neither."""

from __future__ import annotations

import json
import os
import re
import signal
from collections.abc import Collection
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from factory.errors import FactoryError

# Format 2: the manifest is typed (schemas/manifest.py), holds the planner and rollout settings,
# and the dashboard's views live in their own document (views.json). Format 1 is not read: its
# views sat in the manifest and its settings were incomplete.
FORMAT_VERSION = 2
READABLE_FORMATS = (2,)
FIELDS = ("object_pose", "robot_q", "action")
META_FIELDS = ("episode_ends", "episode_demo", "episode_contact_end")
CHUNK_ROWS = 10_000  # time-chunk length of every array
MANIFEST = "manifest.json"
VIEWS = "views.json"
VERSION_PATTERN = r"^v[1-9][0-9]{0,8}$"  # the one rule for version names (v1, v2, ...)
VERSION_RE = re.compile(VERSION_PATTERN)
FAILPOINT_ENV = "FACTORY_FAILPOINT"


class StoreError(FactoryError):
    """A dataset store problem a user can act on (unknown version, bad name, ...)."""


class UnreadableFormat(StoreError):
    """A version written in a manifest format this code does not read."""


class BadDocument(StoreError):
    """A version's manifest or other JSON document that is damaged or does not fit its schema."""


def check_format(version: str, manifest: dict) -> None:
    """UnreadableFormat unless the manifest's format_version is one this code reads."""
    fmt = manifest.get("format_version")
    if fmt not in READABLE_FORMATS:
        readable = ", ".join(str(v) for v in READABLE_FORMATS)
        newer = isinstance(fmt, int) and fmt > max(READABLE_FORMATS)
        hint = "a newer contact-factory wrote it" if newer else "regenerate it with this version"
        raise UnreadableFormat(
            f"dataset {version} has manifest format {fmt!r}; this contact-factory reads format {readable} ({hint})"
        )


def failpoint(name: str) -> None:
    """Kill this process with SIGKILL when $FACTORY_FAILPOINT names this point (fault-injection tests)."""
    if os.environ.get(FAILPOINT_ENV) == name:
        os.kill(os.getpid(), signal.SIGKILL)


def field_stats(arr: np.ndarray) -> dict:
    """Shape, dtype and per-dimension min, max, mean, std (the normalisation statistics)."""
    a = np.asarray(arr, dtype=np.float64)
    stats = {"shape": list(arr.shape), "dtype": str(arr.dtype)}
    if a.ndim == 2 and len(a):
        stats.update(
            {
                k: [float(x) for x in f(a, axis=0)]
                for k, f in (("min", np.min), ("max", np.max), ("mean", np.mean), ("std", np.std))
            }
        )
    return stats


def compare_files(manifest: dict, actual: dict[str, str], zarr_json: bytes | None) -> list[str]:
    """What differs between a manifest and the hashes and root attributes found (both homes)."""
    expected = manifest.get("files", {})
    problems = [f"{rel}: sha256 mismatch" for rel in sorted(expected) if rel in actual and actual[rel] != expected[rel]]
    problems += [f"{rel}: missing" for rel in sorted(set(expected) - set(actual))]
    problems += [f"{rel}: not in the manifest" for rel in sorted(set(actual) - set(expected))]
    if zarr_json is None:
        problems.append("zarr.json: missing")
        return problems
    try:
        attrs = json.loads(zarr_json).get("attributes", {})
        if attrs != {k: v for k, v in manifest.items() if k != "files"}:
            problems.append("zarr.json: group attributes differ from manifest.json")
    except (ValueError, AttributeError) as e:
        problems.append(f"zarr.json: unreadable ({e})")
    return problems


def count_problems(manifest: dict, arrays, views: dict | None = None) -> list[str]:
    """What the manifest's counts say against what the arrays (and views) hold.

    `arrays` maps "group/name" to an array (numpy or Zarr: only meta arrays are read whole).
    Every published demo has at least one episode and every episode at least one step, so the
    demo, episode and step counts of the manifest, the per-demo arrays, the episode index and
    the views all agree. Checks only the counts the manifest states (a bare store test's
    manifest states none)."""
    if "num_demos" not in manifest:
        return []
    problems: list[str] = []

    def have(name: str) -> bool:
        if name not in arrays:
            problems.append(f"{name}: missing")
            return False
        return True

    n_demos, n_eps, n_steps = manifest["num_demos"], manifest.get("num_episodes"), manifest.get("num_steps")
    demos = manifest.get("demos")
    if isinstance(demos, list) and len(demos) != n_demos:
        problems.append(f"manifest: {len(demos)} demo records for num_demos {n_demos}")
    for name in ("meta/demo_seed", "meta/demo_attempt", "meta/demo_goal"):
        if name in arrays and arrays[name].shape[0] != n_demos:
            problems.append(f"{name}: {arrays[name].shape[0]} rows for num_demos {n_demos}")
    if not (have("meta/episode_ends") and have("meta/episode_demo")):
        return problems
    ends = np.asarray(arrays["meta/episode_ends"][:], np.int64)
    owner = np.asarray(arrays["meta/episode_demo"][:], np.int64)
    if n_eps is not None and len(ends) != n_eps:
        problems.append(f"meta/episode_ends: {len(ends)} episodes for num_episodes {n_eps}")
    if len(owner) != len(ends):
        problems.append(f"meta/episode_demo: {len(owner)} rows for {len(ends)} episodes")
    if len(ends) and (ends[0] <= 0 or np.any(np.diff(ends) <= 0)):
        problems.append("meta/episode_ends: an episode without steps")
    total = int(ends[-1]) if len(ends) else 0
    if n_steps is not None and total != n_steps:
        problems.append(f"meta/episode_ends: {total} steps for num_steps {n_steps}")
    for name in sorted(arrays):
        if name.split("/")[0] in ("data", "plan") and name != "plan/episode_ends" and arrays[name].shape[0] != total:
            problems.append(f"{name}: {arrays[name].shape[0]} rows for {total} steps")
    if len(owner) == len(ends):
        have_data = set(owner.tolist())
        empty = sorted(set(range(n_demos)) - have_data)
        stray = sorted(have_data - set(range(n_demos)))
        if empty:
            problems.append(f"meta/episode_demo: demos {empty[:10]} have no episodes")
        if stray:
            problems.append(f"meta/episode_demo: demo indices {stray[:10]} outside 0..{n_demos - 1}")
        if len(owner) and np.any(np.diff(owner) < 0):
            problems.append("meta/episode_demo: episodes out of demo order")
    if "meta/episode_contact_end" in arrays and len(owner) == len(ends):
        ce = np.asarray(arrays["meta/episode_contact_end"][:], np.int64)
        starts = np.concatenate([[0], ends[:-1]]) if len(ends) else ends
        if len(ce) != len(ends) or np.any(ce < starts) or np.any(ce > ends):
            problems.append("meta/episode_contact_end: outside its episode")
    if views is not None:
        # The views hold the first demos in publication order: entry i is demo i, of its attempt.
        attempts = np.asarray(arrays["meta/demo_attempt"][:]) if "meta/demo_attempt" in arrays else None
        for kind in ("curves", "examples"):
            entries = views.get(kind, [])
            if not isinstance(entries, list) or len(entries) > n_demos:
                problems.append(f"{VIEWS}: more {kind} than demos")
                continue
            for i, v in enumerate(entries):
                if not isinstance(v, dict) or v.get("demo") != i:
                    problems.append(f"{VIEWS}: {kind} entry {i} is not demo {i}")
                    break
                if kind == "curves" and attempts is not None and len(attempts) > i and v.get("attempt") != attempts[i]:
                    problems.append(
                        f"{VIEWS}: curve {i} names attempt {v.get('attempt')}, demo {i} is attempt {attempts[i]}"
                    )
                    break
    return problems


def content_problems(store: DatasetStore, version: str, manifest: dict) -> list[str]:
    """count_problems of a published version, read through its store (either kind of home)."""
    if "num_demos" not in manifest:
        return []
    try:
        views = store.document(version, VIEWS)
    except StoreError:
        views = None  # its absence is a file problem, reported by the hash comparison
    return count_problems(manifest, group_arrays(store.open(version)), views)


def group_arrays(group) -> dict:
    """ "group/name" -> array of a version's Zarr group (data, meta, plan)."""
    out = {}
    for g in ("data", "meta", "plan"):
        if g in group:
            for name, arr in group[g].arrays():
                out[f"{g}/{name}"] = arr
    return out


class DatasetStore(Protocol):
    """What every home offers (a local folder: `Store`; a bucket: `factory.data.bucket.BucketStore`)."""

    home: Any  # what open_store takes to open this home again (a Path or an s3:// URL)

    @property
    def url(self) -> str: ...
    @property
    def local(self) -> Path: ...
    def check(self) -> None: ...
    def versions(self) -> list[str]: ...
    def location(self, version: str) -> str: ...
    def manifest(self, version: str) -> dict: ...
    def manifest_sha256(self, version: str) -> str: ...
    def document(self, version: str, name: str) -> dict: ...
    def open(self, version: str) -> Any: ...
    def verify(self, version: str) -> list[str]: ...
    def published_version(self, job_id: str) -> str | None: ...
    def create_staging(self, job_id: str) -> Any: ...
    def discard_staging(self, job_id: str, wait: bool = ...) -> bool: ...
    def clean_staging(self, keep: Collection[str] = ...) -> list[str]: ...
    def gc(self, grace_s: float = ..., keep: Collection[str] = ...) -> list[str]: ...
    def publish(self, staging: Any, manifest: dict) -> str: ...
