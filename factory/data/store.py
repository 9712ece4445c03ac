"""The versioned dataset store: immutable `datasets/vN/` folders under one home folder.

Layout of the home folder:
    datasets/vN/        published versions (Zarr v3 group + manifest.json), read-only
    staging/<job>/      work in progress of one job; `staging/<job>.lock` is flock-ed by its owner
    ray/                the embedded Ray's temporary files
    .publish.lock       serialises version allocation between concurrent committers

Publishing is the only way a version appears: the committer writes the manifest into the staged
group, syncs every file, and renames the folder to `datasets/vN` (the rename is the commit point,
atomic on POSIX). A job killed at any moment leaves at most a staging folder, which the next run
removes once no live process holds its lock.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import stat
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from factory.data.format import (
    CHUNK_ROWS,
    FORMAT_VERSION,
    MANIFEST,
    VERSION_RE,
    BadDocument,
    DatasetStore,
    StoreError,
    check_format,
    compare_files,
    content_problems,
    failpoint,
)
from factory.fsio import atomic_open, atomic_write_bytes, atomic_write_json, fsync_path

HOME_ENV = "FACTORY_HOME"


def _read_json(version: str, path: Path) -> dict:
    try:
        with open(path) as f:
            doc = json.load(f)
    except FileNotFoundError:
        raise BadDocument(f"dataset {version}: {path.name} is missing") from None
    except (OSError, ValueError) as e:
        raise BadDocument(f"dataset {version}: {path.name} is unreadable ({e})") from None
    if not isinstance(doc, dict):
        raise BadDocument(f"dataset {version}: {path.name} is not a JSON object")
    return doc


def resolve_home(home: str | os.PathLike | None = None) -> Path:
    """A local home: --home, else $FACTORY_HOME, else ./factory-data."""
    home = home or os.environ.get(HOME_ENV) or "factory-data"
    if str(home).startswith("s3://"):
        raise StoreError(f"{home} is a bucket home: open it with open_store")
    return Path(home).resolve()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file())


def hashed_files(root: Path) -> dict[str, str]:
    """sha256 of every file under a version, except the two that carry the manifest itself."""
    out = {}
    for p in _files(root):
        rel = p.relative_to(root).as_posix()
        if rel not in (MANIFEST, "zarr.json"):
            out[rel] = sha256_file(p)
    return out


def _make_writable(root: Path) -> None:
    for p in [root, *root.rglob("*")]:
        if p.is_dir() and not p.is_symlink():
            p.chmod(p.stat().st_mode | stat.S_IWUSR | stat.S_IXUSR | stat.S_IRUSR)


def remove_tree(root: Path) -> None:
    """Delete a folder even if it was made read-only."""
    if root.exists():
        _make_writable(root)
        shutil.rmtree(root)


def write_layout(
    root: Path,
    data: dict[str, np.ndarray],
    meta: dict[str, np.ndarray],
    plan: dict[str, np.ndarray],
    extra_meta: dict[str, np.ndarray] | None = None,
) -> None:
    """Write the arrays of one dataset as a Zarr v3 group at `root` (time-chunked, zstd)."""
    import zarr

    g = zarr.open_group(root, mode="w", zarr_format=3)
    for group_name, arrays in (("data", data), ("meta", {**meta, **(extra_meta or {})}), ("plan", plan)):
        sub = g.require_group(group_name)
        for name, arr in arrays.items():
            arr = np.ascontiguousarray(arr)
            chunks = (CHUNK_ROWS,) + arr.shape[1:] if arr.shape[0] else (1,) + arr.shape[1:]
            sub.create_array(name, data=arr, chunks=chunks)


class LocalFolder:
    """A folder of whole files (a job's shards, a run's checkpoints) on a file system every
    worker mounts, written through the atomic write."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.url = str(self.path)

    def put(self, name: str, data: bytes) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(self.path / name, data)

    def get(self, name: str) -> bytes:
        return (self.path / name).read_bytes()

    def exists(self, name: str) -> bool:
        return (self.path / name).exists()

    def names(self) -> list[str]:
        return sorted(p.name for p in self.path.iterdir() if p.is_file()) if self.path.is_dir() else []


def folder_at(url: str):
    """A folder of whole files at a local path or an s3:// prefix (LocalFolder or BucketFolder)."""
    from factory.data.bucket import BucketFolder, is_bucket

    return BucketFolder(url) if is_bucket(url) else LocalFolder(url)


def open_store(home: str | os.PathLike | None = None) -> DatasetStore:
    """The store of a home: --home, else $FACTORY_HOME, else ./factory-data; `s3://bucket/prefix`
    is a home on object storage (factory/data/bucket.py), anything else a local folder."""
    from factory.data.bucket import BucketStore, is_bucket

    url = home if home is not None else os.environ.get(HOME_ENV)
    if is_bucket(url):
        return BucketStore(str(url))
    return Store(home)


@dataclass
class Staging:
    """A job's staging folder, owned (flock-ed) by this process until `release`."""

    path: Path
    lock_path: Path
    _fd: int | None = None

    @property
    def dataset(self) -> Path:
        return self.path / "dataset"

    @property
    def shards(self) -> Path:
        return self.path / "shards"

    @property
    def shards_dir(self) -> LocalFolder:
        return LocalFolder(self.shards)

    @property
    def shards_url(self) -> str:
        return str(self.shards)

    def read_identity(self) -> dict | None:
        p = self.path / "identity.json"
        return json.loads(p.read_text()) if p.exists() else None

    def write_identity(self, identity: dict) -> None:
        atomic_write_json(self.path / "identity.json", identity)

    def write_document(self, name: str, doc: dict) -> None:
        self.dataset.mkdir(parents=True, exist_ok=True)
        atomic_write_json(self.dataset / name, doc)

    def release(self, remove: bool = True) -> None:
        if remove:
            remove_tree(self.path)
            self.lock_path.unlink(missing_ok=True)
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


class Store:
    """All dataset versions under one home folder."""

    def __init__(self, home: str | os.PathLike | None = None):
        self.home = resolve_home(home)
        self.datasets = self.home / "datasets"
        self.staging_root = self.home / "staging"
        self._manifests: dict[str, tuple[int, dict]] = {}  # version -> (mtime_ns, parsed manifest)

    # --- reading -----------------------------------------------------------------------------
    def versions(self) -> list[str]:
        """Published versions, oldest first."""
        if not self.datasets.is_dir():
            return []
        vs = [p.name for p in self.datasets.iterdir() if VERSION_RE.match(p.name) and (p / MANIFEST).is_file()]
        return sorted(vs, key=lambda v: int(v[1:]))

    def path(self, version: str) -> Path:
        """The folder of a published version; StoreError if the name is bad or it does not exist."""
        if not isinstance(version, str) or not VERSION_RE.match(version):
            raise StoreError(f"bad dataset version {version!r}: versions are named v1, v2, ...")
        p = self.datasets / version
        if not (p / MANIFEST).is_file():
            known = ", ".join(self.versions()) or "none"
            raise StoreError(f"dataset {version} not found in {self.datasets} (published versions: {known})")
        return p

    def manifest(self, version: str) -> dict:
        """The parsed manifest (cached while the file is unchanged; treat it as read-only)."""
        path = self.path(version) / MANIFEST
        mtime = path.stat().st_mtime_ns
        hit = self._manifests.get(version)
        if hit is None or hit[0] != mtime:
            man = _read_json(version, path)
            check_format(version, man)
            hit = (mtime, man)
            self._manifests[version] = hit
        return hit[1]

    def document(self, version: str, name: str) -> dict:
        """A JSON document of a published version (e.g. VIEWS), as parsed JSON (BadDocument if it
        is missing or damaged)."""
        return _read_json(version, self.path(version) / name)

    def manifest_sha256(self, version: str) -> str:
        return sha256_file(self.path(version) / MANIFEST)

    def open(self, version: str):
        """The version's Zarr group, read-only."""
        import zarr

        return zarr.open_group(self.path(version), mode="r")

    def verify(self, version: str) -> list[str]:
        """Every problem found: changed, missing or unexpected files, attributes that disagree,
        counts that differ from the arrays."""
        root = self.path(version)
        try:
            zarr_json = (root / "zarr.json").read_bytes()
        except OSError:
            zarr_json = None
        man = self.manifest(version)
        problems = compare_files(man, hashed_files(root), zarr_json)
        return problems or content_problems(self, version, man)

    def published_version(self, job_id: str) -> str | None:
        """The version job `job_id` published, if any (each job publishes at most once)."""
        for v in self.versions():
            try:
                if self.manifest(v).get("job_id") == job_id:
                    return v
            except StoreError:
                continue  # a damaged or foreign version is no job's
        return None

    def location(self, version: str) -> str:
        return str(self.path(version))

    @property
    def url(self) -> str:
        return str(self.home)

    @property
    def local(self) -> Path:
        """This machine's state for the home (the job database, Ray's files): the home itself."""
        return self.home

    def check(self) -> None:
        """Nothing to check for a local folder (it is created on first write)."""

    def gc(self, grace_s: float = 0.0, keep: Collection[str] = frozenset()) -> list[str]:
        """Staging no live process owns (a folder's lock tells, so there is no grace period)."""
        return self.clean_staging(keep)

    # --- writing -----------------------------------------------------------------------------
    def create_staging(self, job_id: str) -> Staging:
        """A staging folder for `job_id`, locked by this process (kept if it already exists: resume)."""
        self.staging_root.mkdir(parents=True, exist_ok=True)
        lock_path = self.staging_root / f"{job_id}.lock"
        fd = _try_lock(lock_path)
        if fd is None:
            raise StoreError(f"job {job_id} is already running in another process")
        st = Staging(self.staging_root / job_id, lock_path, fd)
        st.path.mkdir(exist_ok=True)
        return st

    def discard_staging(self, job_id: str, wait: bool = False) -> bool:
        """Remove one job's staging unless a live process owns it; True if it was there (a
        lock dies with its owner, so there is nothing to wait for: `wait` is for bucket homes)."""
        path = self.staging_root / job_id
        if not path.is_dir():
            return False
        lock_path = self.staging_root / f"{job_id}.lock"
        fd = _try_lock(lock_path)
        if fd is None:
            return False  # a live job owns it
        try:
            remove_tree(path)
            lock_path.unlink(missing_ok=True)
            return True
        finally:
            os.close(fd)

    def clean_staging(self, keep: Collection[str] = frozenset()) -> list[str]:
        """Remove staging folders no live process owns (except those in `keep`); returns their names."""
        if not self.staging_root.is_dir():
            return []
        names = sorted(p.name for p in self.staging_root.iterdir() if p.is_dir() and p.name not in keep)
        return [n for n in names if self.discard_staging(n)]

    def publish(self, staging: Staging, manifest: dict) -> str:
        """Commit the staged group as the next version and return its name ("vN").

        `manifest` is completed here with `version`, `format_version` and the file hashes.
        """
        src = staging.dataset
        files = hashed_files(src)
        size = sum(p.stat().st_size for p in _files(src))
        self.datasets.mkdir(parents=True, exist_ok=True)
        lock_fd = os.open(self.home / ".publish.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(lock_fd, fcntl.LOCK_EX)  # one committer at a time picks the next number
            job_id = manifest.get("job_id")
            if job_id and (done := self.published_version(job_id)) is not None:
                return done  # committed by an earlier run of the job: once is all
            existing = [int(p.name[1:]) for p in self.datasets.iterdir() if VERSION_RE.match(p.name)]
            version = f"v{max(existing, default=0) + 1}"
            man = {**manifest, "format_version": FORMAT_VERSION, "version": version, "size_bytes": size}
            failpoint("publish:before_manifest")
            _write_zarr_attrs(src, man)
            atomic_write_json(src / MANIFEST, {**man, "files": files})
            failpoint("publish:after_manifest")
            for p in _files(src):
                fsync_path(p)
                p.chmod(0o444)
            for d in sorted({p.parent for p in _files(src)} | {src}, key=lambda d: -len(d.parts)):
                fsync_path(d)
            dst = self.datasets / version
            os.rename(src, dst)
            fsync_path(self.datasets)
            failpoint("publish:after_rename")
            for d in sorted([dst, *(p for p in dst.rglob("*") if p.is_dir())], key=lambda d: -len(d.parts)):
                d.chmod(0o555)
            return version
        finally:
            os.close(lock_fd)


def _try_lock(path: Path) -> int | None:
    """An exclusive flock on `path` (the open fd), or None if another process holds it.

    The kernel drops the lock when its holder dies, SIGKILL included, so a held lock means a live owner.
    """
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return fd
    except BlockingIOError:
        os.close(fd)
        return None


def _write_zarr_attrs(root: Path, attrs: dict) -> None:
    """Replace the root group's attributes (zarr.json) atomically."""
    path = root / "zarr.json"
    with open(path) as f:
        meta = json.load(f)
    meta["attributes"] = attrs
    with atomic_open(path) as f:
        f.write(json.dumps(meta, indent=2).encode())
