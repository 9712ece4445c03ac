"""Dataset homes on S3-compatible object storage: `--home s3://bucket/prefix`.

Object storage has no rename, so a version cannot appear by moving a folder into place. Layout
under the home prefix:
    objects/<job>-<nonce>/  one version's Zarr group, views.json and manifest.json (written last);
                            a prefix is written by one publisher and never reused
    refs/vN.json            the commit point: {"version", "prefix", "manifest_sha256"}, created
                            with If-None-Match: * (the first publisher of a name wins) and never
                            rewritten
    latest.json             a moving pointer to the newest version, replaced only with If-Match
    staging/<job>/          a job's identity, lease and shards while it runs
    runs/<run>/             training checkpoints

Readers go ref -> manifest (its sha256 is in the ref) -> file hashes, so an object under a
prefix that no ref names is never read as data. A publisher killed at any moment leaves either
no new ref (its objects are collected by `gc` after a grace period) or a complete version.

Credentials and endpoint come from the standard AWS variables (AWS_ACCESS_KEY_ID,
AWS_SECRET_ACCESS_KEY, AWS_SESSION_TOKEN, AWS_REGION, AWS_ENDPOINT_URL, AWS_ALLOW_HTTP), which
obstore reads itself.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import secrets
import socket
import threading
import time
from collections.abc import Collection, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path

from factory.data.format import (
    FORMAT_VERSION,
    MANIFEST,
    VERSION_RE,
    BadDocument,
    StoreError,
    check_format,
    compare_files,
    content_problems,
    failpoint,
)

SCHEME = "s3://"
BUCKET_RE = re.compile(r"^[a-z0-9][a-z0-9.\-]{1,61}[a-z0-9]$")  # S3's bucket naming rules
LEASE_ENV = "FACTORY_LEASE_SECONDS"  # how long a job's staging stays its owner's without renewal


def lease_seconds() -> float:
    return float(os.environ.get(LEASE_ENV) or 120.0)


GC_GRACE_S = 24 * 3600.0  # unreferenced objects younger than this may belong to a live publisher


def is_bucket(home: str | os.PathLike | None) -> bool:
    return isinstance(home, str) and home.startswith(SCHEME)


class BucketError(StoreError):
    """The object store cannot be reached or refuses us; one line that says what to check."""


@dataclass(frozen=True)
class BucketHome:
    """`s3://bucket/prefix`, parsed and checked."""

    bucket: str
    prefix: str

    @classmethod
    def parse(cls, url: str) -> BucketHome:
        rest = url[len(SCHEME) :] if url.startswith(SCHEME) else ""
        bucket, _, prefix = rest.partition("/")
        if not BUCKET_RE.match(bucket):
            raise BucketError(f"bad home {url!r}: expected s3://<bucket>/<prefix> with a valid S3 bucket name")
        prefix = prefix.strip("/")
        if any(part in ("", ".", "..") for part in prefix.split("/")) and prefix:
            raise BucketError(f"bad home {url!r}: the prefix has an empty, '.' or '..' part")
        return cls(bucket, prefix)

    def key(self, *parts: str) -> str:
        return "/".join(p.strip("/") for p in (self.prefix, *parts) if p.strip("/"))

    def url(self, *parts: str) -> str:
        return f"{SCHEME}{self.bucket}/{self.key(*parts)}"

    def client(self, *parts: str):
        """An obstore S3Store rooted at `prefix/parts` (credentials and endpoint from the AWS
        variables), kept per process so that requests share its connection pool."""
        env = tuple(os.environ.get(k, "") for k in _CLIENT_ENV)
        return _client(self.bucket, self.key(*parts), env)

    def describe(self) -> str:
        ep = os.environ.get("AWS_ENDPOINT_URL") or f"AWS S3 ({os.environ.get('AWS_REGION') or 'default region'})"
        return f"{self.url()} at {ep}"


# The variables a client is built from: a change to any of them (a test pointing the process at
# another endpoint) builds a new client.
_CLIENT_ENV = (
    "AWS_ENDPOINT_URL",
    "AWS_ALLOW_HTTP",
    "AWS_REGION",
    "AWS_DEFAULT_REGION",
    "AWS_ACCESS_KEY_ID",
    "AWS_SECRET_ACCESS_KEY",
    "AWS_SESSION_TOKEN",
)


@functools.lru_cache(maxsize=64)
def _client(bucket: str, key: str, env: tuple[str, ...]):
    from obstore.store import S3Store

    opts = {"connect_timeout": "10s", "timeout": "120s"}
    if os.environ.get("AWS_ALLOW_HTTP", "").lower() == "true":
        opts["allow_http"] = "true"
    return S3Store(
        bucket,
        prefix=key or None,
        client_options=opts,  # type: ignore[arg-type]
        retry_config={"max_retries": 3, "retry_timeout": timedelta(seconds=60)},
    )


@contextmanager
def translated(home: BucketHome) -> Iterator[None]:
    """Turn the object store's errors into one BucketError line a user can act on."""
    import obstore.exceptions as ox

    try:
        yield
    except (ox.UnauthenticatedError, ox.PermissionDeniedError) as e:
        raise BucketError(
            f"{home.describe()} refused the credentials ({_first_line(e)}); check AWS_ACCESS_KEY_ID, "
            "AWS_SECRET_ACCESS_KEY and the bucket's policy"
        ) from None
    except ox.GenericError as e:
        msg = str(e)
        if refused_credentials(msg):
            raise BucketError(
                f"{home.describe()} refused the credentials; check AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY "
                "and the bucket's policy"
            ) from None
        if "NoSuchBucket" in msg:
            raise BucketError(f"{home.describe()}: bucket {home.bucket} does not exist") from None
        raise BucketError(
            f"cannot reach {home.describe()} ({_first_line(e)}); check AWS_ENDPOINT_URL, AWS_REGION and the network"
        ) from None


# How the object store says a request was refused: S3's error codes, or the HTTP status. A bare
# "403" is no evidence: the store's messages also hold durations ("in 1.403612ms").
_REFUSED = re.compile(r"InvalidAccessKeyId|SignatureDoesNotMatch|AccessDenied|status code: 403\b")


def refused_credentials(message: str) -> bool:
    """Whether an object store's error message says the request's credentials were refused."""
    return _REFUSED.search(message) is not None


def _first_line(e: Exception) -> str:
    line = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    line = re.sub(r"<\?xml.*", "", line).strip(" :")
    return line[:200]


def _json_bytes(obj) -> bytes:
    return (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode()


class BucketFolder:
    """A folder of whole files under an s3:// prefix (a job's shards, written by workers on any
    node; a run's checkpoints). An object appears whole or not at all: no temporary name."""

    def __init__(self, url: str):
        self.url = url
        self.home = BucketHome.parse(url)
        self._client = None

    def _store(self):
        if self._client is None:
            self._client = self.home.client()
        return self._client

    def put(self, name: str, data: bytes) -> None:
        import obstore

        with translated(self.home):
            obstore.put(self._store(), name, data)

    def get(self, name: str) -> bytes:
        import obstore

        with translated(self.home):
            return bytes(obstore.get(self._store(), name).bytes())

    def exists(self, name: str) -> bool:
        return name in self.names()

    def names(self) -> list[str]:
        import obstore

        with translated(self.home):
            return sorted(m["path"] for batch in obstore.list(self._store()) for m in batch)


@dataclass
class BucketStaging:
    """A job's staging in the bucket, held by a lease this process renews until `release`."""

    home: BucketHome
    job_id: str
    object_prefix: str  # objects/<job>-<nonce>: where this run's version is written
    owner: str
    lost: str | None = None  # why the lease is no longer ours, once another owner took it
    _etag: str | None = None
    _stop: threading.Event = field(default_factory=threading.Event)
    _renewing: threading.Lock = field(default_factory=threading.Lock)
    _thread: threading.Thread | None = None

    @property
    def shards_dir(self) -> BucketFolder:
        return BucketFolder(self.home.url("staging", self.job_id, "shards"))

    @property
    def shards_url(self) -> str:
        return self.shards_dir.url

    @property
    def dataset(self):
        """The Zarr store the job writes its version's arrays into (through obstore)."""
        import zarr

        return zarr.storage.ObjectStore(self.home.client(self.object_prefix))

    def read_identity(self) -> dict | None:
        return _get_json(self.home, self.home.key("staging", self.job_id, "identity.json"))

    def write_identity(self, identity: dict) -> None:
        _put(self.home, self.home.key("staging", self.job_id, "identity.json"), _json_bytes(identity))

    def write_document(self, name: str, doc: dict) -> None:
        _put(self.home, self.home.key(self.object_prefix, name), _json_bytes(doc))

    @property
    def lease_key(self) -> str:
        return self.home.key("staging", self.job_id, "lease.json")

    def start_lease(self, etag: str | None) -> None:
        """Take the lease (a conditional write over the lapsed lease whose e-tag is `etag`, or a
        create where there was none), then renew it in the background."""
        self._etag = _write_lease(self.home, self.lease_key, self.owner, etag)
        self._thread = threading.Thread(target=self._renew_loop, name=f"lease-{self.job_id}", daemon=True)
        self._thread.start()

    def _renew(self) -> None:
        """Extend the lease if it is still ours: an If-Match on the e-tag this owner last wrote.
        Anything else (another owner took it over, or it is gone) means the job is no longer
        this process's: `lost` says so and the job stops at its next step."""
        # One renewal at a time: the background renewal and a commit's check would otherwise
        # race with the same e-tag, and the loser would take its own lease for another's.
        with self._renewing:
            try:
                self._etag = _write_lease(self.home, self.lease_key, self.owner, self._etag or "")
            except LeaseTaken as e:
                self.lost = f"job {self.job_id} lost its lease: {e}"
                self._stop.set()

    def _renew_loop(self) -> None:
        while not self._stop.wait(lease_seconds() / 4):
            try:
                self._renew()
            except BucketError:
                pass  # unreachable for now: the next renewal tries again before the lease lapses

    def check_lease(self) -> None:
        """Renew now; BucketError if the lease is no longer this owner's (before a commit)."""
        if not self.lost:
            self._renew()
        if self.lost:
            raise LeaseLost(self.lost)

    def release(self, remove: bool = True) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self.lost:
            return  # the staging belongs to the owner that took it over: leave it alone
        if remove:
            _delete_prefix(self.home, self.home.key("staging", self.job_id) + "/")
        else:
            _delete(self.home, self.lease_key)


class LeaseTaken(BucketError):
    """A job's lease is held by another owner (or changed under a conditional write)."""


class LeaseLost(BucketError):
    """This process's job was taken over by another owner: it must not commit."""


def _write_lease(home: BucketHome, key: str, owner: str, etag: str | None) -> str:
    """Write {owner, expires} at `key` with a condition: create-only when `etag` is None, else
    If-Match `etag`; returns the new e-tag. LeaseTaken when the condition fails."""
    import obstore
    import obstore.exceptions as ox

    lease = {"owner": owner, "expires": time.time() + lease_seconds()}
    mode = "create" if etag is None else {"e_tag": etag}
    try:
        with translated(home):
            try:
                r = obstore.put(_bucket_client(home), key, _json_bytes(lease), mode=mode)  # type: ignore[arg-type]
            except (ox.AlreadyExistsError, ox.PreconditionError) as e:
                # A client retry after a lost reply meets its own first write: still ours.
                cur = _get(home, key)
                if cur is not None and _owner_of(cur[0]) == owner:
                    return str(cur[1].get("e_tag"))
                raise LeaseTaken(_holder(home, key)) from e
    except LeaseTaken:
        raise
    except BucketError:
        # Perhaps a lost reply to a write that happened: read back whether the lease is ours.
        cur = _get(home, key)
        if cur is not None and _owner_of(cur[0]) == owner:
            return str(cur[1].get("e_tag"))
        raise
    return str(r["e_tag"])


def _owner_of(raw: bytes) -> str | None:
    try:
        doc = json.loads(raw)
    except ValueError:
        return None
    return str(doc.get("owner")) if isinstance(doc, dict) else None


def _holder(home: BucketHome, key: str) -> str:
    hit = _get(home, key)
    return f"{_owner_of(hit[0]) if hit else 'nobody'} holds it now"


def _bucket_client(home: BucketHome):
    """A client at the bucket's root: keys passed to it are full keys (home.key(...))."""
    return BucketHome(home.bucket, "").client()


def _put(home: BucketHome, key: str, data: bytes, mode=None) -> None:
    import obstore

    with translated(home):
        obstore.put(_bucket_client(home), key, data, mode=mode)


def _get(home: BucketHome, key: str) -> tuple[bytes, dict] | None:
    import obstore

    try:
        with translated(home):
            r = obstore.get(_bucket_client(home), key)
            return bytes(r.bytes()), dict(r.meta)
    except FileNotFoundError:
        return None


def _get_json(home: BucketHome, key: str) -> dict | None:
    hit = _get(home, key)
    if hit is None:
        return None
    try:
        doc = json.loads(hit[0])
    except ValueError:
        return None
    return doc if isinstance(doc, dict) else None


def _list(home: BucketHome, key_prefix: str) -> list[dict]:
    import obstore

    with translated(home):
        return [dict(m) for batch in obstore.list(_bucket_client(home), prefix=key_prefix) for m in batch]


def _delete(home: BucketHome, key: str) -> None:
    import obstore

    try:
        with translated(home):
            obstore.delete(_bucket_client(home), key)
    except FileNotFoundError:
        pass


def _delete_prefix(home: BucketHome, key_prefix: str) -> int:
    import obstore

    keys = [m["path"] for m in _list(home, key_prefix)]
    with translated(home):
        for i in range(0, len(keys), 500):
            obstore.delete(_bucket_client(home), keys[i : i + 500])
    return len(keys)


def new_owner() -> str:
    return f"{socket.gethostname()}-{os.getpid()}-{secrets.token_hex(4)}"


def state_dir(home: BucketHome) -> Path:
    """This machine's local state for a bucket home (the job service's database, Ray's temp
    files, preview videos): $FACTORY_STATE_DIR, else ~/.cache/contact-factory/<bucket>-<hash>."""
    base = os.environ.get("FACTORY_STATE_DIR")
    if base:
        return Path(base).resolve()
    digest = hashlib.sha256(home.url().encode()).hexdigest()[:10]
    return Path.home() / ".cache" / "contact-factory" / f"{home.bucket}-{digest}"


@dataclass(frozen=True)
class Lease:
    owner: str | None
    expires: float  # 0 when unreadable (a damaged lease counts as lapsed)
    etag: str


def read_lease(home: BucketHome, job_id: str) -> Lease | None:
    hit = _get(home, home.key("staging", job_id, "lease.json"))
    if hit is None:
        return None
    try:
        doc = json.loads(hit[0])
    except ValueError:
        doc = {}
    expires = doc.get("expires") if isinstance(doc, dict) else None
    owner = doc.get("owner") if isinstance(doc, dict) else None
    return Lease(
        None if owner is None else str(owner),
        float(expires) if isinstance(expires, (int, float)) else 0.0,
        str(hit[1].get("e_tag")),
    )


def lease_alive(home: BucketHome, job_id: str, now: float | None = None) -> str | None:
    """The owner of a fresh lease on the job's staging, or None."""
    lease = read_lease(home, job_id)
    if lease is None or lease.expires < (now or time.time()):
        return None
    return str(lease.owner)


def staging_jobs(home: BucketHome) -> dict[str, float]:
    """Job id -> newest object's age (s) of every staging in the bucket."""
    root = home.key("staging") + "/"
    newest: dict[str, float] = {}
    for m in _list(home, root):
        job = m["path"][len(root) :].split("/", 1)[0]
        t = m["last_modified"].timestamp()
        newest[job] = max(newest.get(job, 0.0), t)
    now = time.time()
    return {j: now - t for j, t in newest.items()}


def object_prefixes(home: BucketHome) -> dict[str, float]:
    """objects/<id> -> age (s) of its newest object."""
    root = home.key("objects") + "/"
    newest: dict[str, float] = {}
    for m in _list(home, root):
        pid = m["path"][len(root) :].split("/", 1)[0]
        newest[pid] = max(newest.get(pid, 0.0), m["last_modified"].timestamp())
    now = time.time()
    return {f"objects/{p}": now - t for p, t in newest.items()}


def collect(home: BucketHome, referenced: Collection[str], keep_jobs: Collection[str], grace_s: float) -> list[str]:
    """Delete unreferenced version prefixes and lease-less staging older than `grace_s`; returns what went."""
    removed = []
    for prefix, age in sorted(object_prefixes(home).items()):
        if prefix not in referenced and age >= grace_s:
            _delete_prefix(home, home.key(prefix) + "/")
            removed.append(prefix)
    for job, age in sorted(staging_jobs(home).items()):
        if job in keep_jobs or lease_alive(home, job) is not None or age < grace_s:
            continue
        _delete_prefix(home, home.key("staging", job) + "/")
        removed.append(f"staging/{job}")
    return removed


class BucketStore:
    """All dataset versions under one `s3://bucket/prefix` home (the interface of `Store`)."""

    def __init__(self, url: str):
        self.home = url
        self.bucket = BucketHome.parse(url)
        self.local = state_dir(self.bucket)
        self._refs: dict[str, dict] = {}  # refs and manifests never change once written
        self._manifests: dict[str, tuple[bytes, dict]] = {}

    def __repr__(self) -> str:
        return f"BucketStore({self.home!r})"

    @property
    def url(self) -> str:
        return self.bucket.url()

    def check(self) -> None:
        """BucketError unless the bucket answers a listing (reachable, credentials accepted)."""
        _list(self.bucket, self.bucket.key("refs") + "/")

    # --- reading -----------------------------------------------------------------------------
    def versions(self) -> list[str]:
        root = self.bucket.key("refs") + "/"
        names = [m["path"][len(root) :].removesuffix(".json") for m in _list(self.bucket, root)]
        return sorted((n for n in names if VERSION_RE.match(n)), key=lambda v: int(v[1:]))

    def ref(self, version: str) -> dict:
        if not isinstance(version, str) or not VERSION_RE.match(version):
            raise StoreError(f"bad dataset version {version!r}: versions are named v1, v2, ...")
        if version not in self._refs:
            ref = _get_json(self.bucket, self.bucket.key("refs", f"{version}.json"))
            if ref is None:
                known = ", ".join(self.versions()) or "none"
                raise StoreError(f"dataset {version} not found in {self.url} (published versions: {known})")
            if not isinstance(ref.get("prefix"), str) or not isinstance(ref.get("manifest_sha256"), str):
                raise StoreError(f"dataset {version}: its ref in {self.url} is damaged")
            self._refs[version] = ref
        return self._refs[version]

    def location(self, version: str) -> str:
        return self.bucket.url(self.ref(version)["prefix"])

    def _manifest_bytes(self, version: str) -> tuple[bytes, dict]:
        if version not in self._manifests:
            ref = self.ref(version)
            hit = _get(self.bucket, self.bucket.key(ref["prefix"], MANIFEST))
            if hit is None:
                raise BadDocument(f"dataset {version}: {MANIFEST} is missing")
            raw = hit[0]
            if hashlib.sha256(raw).hexdigest() != ref["manifest_sha256"]:
                raise BadDocument(f"dataset {version}: {MANIFEST} does not match the sha256 its ref names")
            try:
                man = json.loads(raw)
            except ValueError as e:
                raise BadDocument(f"dataset {version}: {MANIFEST} is unreadable ({e})") from None
            check_format(version, man)
            self._manifests[version] = (raw, man)
        return self._manifests[version]

    def manifest(self, version: str) -> dict:
        return self._manifest_bytes(version)[1]

    def manifest_sha256(self, version: str) -> str:
        return hashlib.sha256(self._manifest_bytes(version)[0]).hexdigest()

    def document(self, version: str, name: str) -> dict:
        hit = _get(self.bucket, self.bucket.key(self.ref(version)["prefix"], name))
        if hit is None:
            raise BadDocument(f"dataset {version}: {name} is missing")
        try:
            doc = json.loads(hit[0])
        except ValueError as e:
            raise BadDocument(f"dataset {version}: {name} is unreadable ({e})") from None
        if not isinstance(doc, dict):
            raise BadDocument(f"dataset {version}: {name} is not a JSON object")
        return doc

    def open(self, version: str):
        """The version's Zarr group, read-only, read through obstore."""
        import zarr

        self.manifest(version)  # the ref and manifest are sound before any array is read
        zs = zarr.storage.ObjectStore(self.bucket.client(self.ref(version)["prefix"]), read_only=True)
        with translated(self.bucket):
            return zarr.open_group(zs, mode="r")

    def verify(self, version: str) -> list[str]:
        man = self.manifest(version)
        prefix = self.bucket.key(self.ref(version)["prefix"]) + "/"
        actual, zarr_json = {}, None
        for m in _list(self.bucket, prefix):
            rel = m["path"][len(prefix) :]
            hit = _get(self.bucket, m["path"])
            if hit is None:
                continue
            if rel == "zarr.json":
                zarr_json = hit[0]
            if rel not in (MANIFEST, "zarr.json"):
                actual[rel] = hashlib.sha256(hit[0]).hexdigest()
        return compare_files(man, actual, zarr_json) or content_problems(self, version, man)

    # --- writing -----------------------------------------------------------------------------
    def create_staging(self, job_id: str, wait: bool = True) -> BucketStaging:
        """The job's staging, under a lease this process takes with a conditional write.

        A fresh lease whose owner stops renewing it (a process that died: a restart of the
        service finds its own jobs so) is waited out and then taken over; one that its owner
        renews (a live process runs the job) is a StoreError, as is any fresh lease when
        `wait` is False."""
        st = BucketStaging(self.bucket, job_id, f"objects/{job_id}-{secrets.token_hex(6)}", new_owner())
        while True:
            lease = read_lease(self.bucket, job_id)
            now = time.time()
            if lease is None or lease.expires < now:
                try:
                    st.start_lease(None if lease is None else lease.etag)
                    return st
                except LeaseTaken:
                    continue  # another process took it first: look at its lease
            if not wait:
                raise StoreError(f"job {job_id} is already running ({lease.owner} holds its lease)")
            # A live owner renews every quarter lease: a new e-tag within that says it is alive.
            time.sleep(min(max(0.0, lease.expires - now) + 0.05, lease_seconds() / 4 + 0.5))
            again = read_lease(self.bucket, job_id)
            if again is not None and again.etag != lease.etag and again.expires >= time.time():
                raise StoreError(f"job {job_id} is already running ({again.owner} holds its lease)")

    def discard_staging(self, job_id: str, wait: bool = False) -> bool:
        """Remove one job's staging unless its lease is fresh; True if there was any. With
        `wait`, a fresh lease that its owner no longer renews is waited out first (a job of
        this service that an earlier, killed run of it held)."""
        if lease_alive(self.bucket, job_id) is not None:
            if not wait:
                return False
            try:
                self.create_staging(job_id).release(remove=True)
            except StoreError:
                return False  # a live owner renews it
            return True
        return _delete_prefix(self.bucket, self.bucket.key("staging", job_id) + "/") > 0

    def published_version(self, job_id: str) -> str | None:
        """The version job `job_id` published, if any: its ref names the job (or its prefix,
        objects/<job>-<nonce>, does)."""
        for v in self.versions():
            try:
                ref = self.ref(v)
            except StoreError:
                continue
            owner = ref.get("job_id") or str(ref["prefix"]).removeprefix("objects/").rsplit("-", 1)[0]
            if owner == job_id:
                return v
        return None

    def clean_staging(self, keep: Collection[str] = frozenset()) -> list[str]:
        """Remove staging whose lease has lapsed (except `keep`); returns the job ids."""
        removed = []
        for job in sorted(staging_jobs(self.bucket)):
            if job not in keep and self.discard_staging(job):
                removed.append(job)
        return removed

    def gc(self, grace_s: float = GC_GRACE_S, keep: Collection[str] = frozenset()) -> list[str]:
        """Collect version prefixes no ref names, and lease-less staging, older than `grace_s`."""
        referenced = {self.ref(v)["prefix"] for v in self.versions()}
        return collect(self.bucket, referenced, keep, grace_s)

    def publish(self, staging: BucketStaging, manifest: dict) -> str:
        """Commit the staged version: manifest last inside its prefix, then the ref, created with
        If-None-Match; a 412 is read back before it is taken for another publisher's version."""
        import obstore.exceptions as ox

        job_id = manifest.get("job_id")
        if job_id and (done := self.published_version(job_id)) is not None:
            return done  # committed by an earlier run of the job: once is all
        prefix = staging.object_prefix
        root = self.bucket.key(prefix) + "/"
        files: dict[str, str] = {}
        size, zarr_meta = 0, None
        for m in _list(self.bucket, root):
            rel = m["path"][len(root) :]
            hit = _get(self.bucket, m["path"])
            if hit is None or rel == MANIFEST:
                continue
            size += len(hit[0])
            if rel == "zarr.json":
                zarr_meta = json.loads(hit[0])
            else:
                files[rel] = hashlib.sha256(hit[0]).hexdigest()
        if zarr_meta is None:
            raise BucketError(f"nothing staged under {self.bucket.url(prefix)}: no zarr.json")
        n = max((int(v[1:]) for v in self.versions()), default=0) + 1
        for _ in range(100):
            version = f"v{n}"
            man = {**manifest, "format_version": FORMAT_VERSION, "version": version, "size_bytes": size}
            failpoint("publish:before_manifest")
            _put(self.bucket, self.bucket.key(prefix, "zarr.json"), _zarr_json({**zarr_meta, "attributes": man}))
            raw = _json_bytes({**man, "files": files})
            _put(self.bucket, self.bucket.key(prefix, MANIFEST), raw)
            failpoint("publish:after_manifest")
            # Only the lease's owner commits: a job taken over while this one was stalled stops.
            staging.check_lease()
            ref = {"version": version, "prefix": prefix, "manifest_sha256": hashlib.sha256(raw).hexdigest()}
            if job_id:
                ref["job_id"] = job_id
            key = self.bucket.key("refs", f"{version}.json")
            try:
                _put(self.bucket, key, _json_bytes(ref), mode="create")
                if os.environ.get("FACTORY_FAILPOINT") == "publish:repeat_ref":
                    # What a client retry after a lost reply does: the same create again (a 412).
                    _put(self.bucket, key, _json_bytes(ref), mode="create")
            except (ox.AlreadyExistsError, ox.PreconditionError, BucketError):
                theirs = _get_json(self.bucket, key)
                if theirs is None:
                    continue  # the create did not happen (a lost request): try the same name again
                if theirs.get("prefix") != prefix:
                    n += 1  # another publisher took this name first
                    continue
            break
        else:
            raise BucketError(f"could not commit a version ref in {self.url} after 100 tries")
        failpoint("publish:after_ref")
        self._move_latest(version)
        return version

    def _move_latest(self, version: str) -> None:
        """Point latest.json at `version` unless it already names a newer one (If-Match)."""
        import obstore.exceptions as ox

        key = self.bucket.key("latest.json")
        for _ in range(20):
            hit = _get(self.bucket, key)
            try:
                if hit is None:
                    _put(self.bucket, key, _json_bytes({"version": version}), mode="create")
                    return
                cur = json.loads(hit[0]).get("version", "v0")
                if int(cur[1:]) >= int(version[1:]):
                    return
                etag = hit[1].get("e_tag")
                _put(self.bucket, key, _json_bytes({"version": version}), mode={"e_tag": etag})
                return
            except (ox.AlreadyExistsError, ox.PreconditionError):
                continue  # moved under us: read it again
        raise BucketError(f"could not move {self.bucket.url('latest.json')} to {version}")

    def latest(self) -> str | None:
        doc = _get_json(self.bucket, self.bucket.key("latest.json"))
        return doc.get("version") if doc else None


def _zarr_json(meta: dict) -> bytes:
    return json.dumps(meta, indent=2).encode()
