"""Where a training run's files live: a local folder, mirrored to the bucket for a bucket home.

The trainer always writes checkpoints to a local folder (torch.save wants a file, and a resumed
step must not wait on the network); `sync` then copies every file that changed to the run's
prefix in the bucket, `runs/<name>/` under the home, one whole object per file. A resume on
another machine fetches latest.pt back first.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

from factory.data.bucket import BucketFolder, BucketHome, is_bucket, state_dir
from factory.data.format import DatasetStore
from factory.fsio import atomic_write_bytes


@dataclass
class RunFolder:
    local: Path
    remote: str | None = None  # s3:// URL of the mirror, or None
    _sent: dict[str, tuple[int, int]] = field(default_factory=dict)

    @property
    def where(self) -> str:
        return self.remote or str(self.local)

    def _bucket(self) -> BucketFolder | None:
        return BucketFolder(self.remote) if self.remote else None

    def has(self, name: str) -> bool:
        b = self._bucket()
        return (self.local / name).exists() or (b is not None and b.exists(name))

    def fetch(self, name: str) -> Path | None:
        """The local copy of `name`, downloaded from the mirror when only it has the file."""
        path = self.local / name
        b = self._bucket()
        if b is not None and b.exists(name):
            self.local.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(path, b.get(name))  # the bucket's copy is the run's: it may be newer
            st = path.stat()
            self._sent[name] = (st.st_size, st.st_mtime_ns)
        return path if path.exists() else None

    def sync(self) -> None:
        """Copy every local file that changed since the last sync to the mirror."""
        b = self._bucket()
        if b is None or not self.local.is_dir():
            return
        for p in sorted(self.local.iterdir()):
            if not p.is_file() or p.name.startswith("."):
                continue
            st = p.stat()
            key = (st.st_size, st.st_mtime_ns)
            if self._sent.get(p.name) != key:
                b.put(p.name, p.read_bytes())
                self._sent[p.name] = key


def run_folder(store: DatasetStore, name: str, out: str | None) -> RunFolder:
    """--out (a folder or an s3:// prefix), else <home>/runs/<name> (mirrored for a bucket home)."""
    if out and is_bucket(out):
        home = BucketHome.parse(out)
        return RunFolder(state_dir(home) / "runs" / Path(home.prefix).name, home.url())
    if out:
        return RunFolder(Path(out))
    if is_bucket(store.url):
        return RunFolder(store.local / "runs" / name, f"{store.url.rstrip('/')}/runs/{name}")
    return RunFolder(store.local / "runs" / name)


def local_checkpoint(arg: str) -> Path:
    """A checkpoint argument as a local file: an s3:// URL is downloaded into the cache (every
    time: latest.pt is rewritten as a run goes on)."""
    if not is_bucket(arg):
        return Path(arg)
    parent, _, name = arg.rpartition("/")
    home = BucketHome.parse(parent)
    digest = hashlib.sha256(arg.encode()).hexdigest()[:12]
    path = state_dir(home) / "checkpoints" / digest / name
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, BucketFolder(parent).get(name))
    return path


def checkpoint_or_exit(p, arg: str) -> Path:
    """--checkpoint (a file or an s3:// URL) as a local file, or exit 2 with one line."""
    from factory.data.format import StoreError

    try:
        path = local_checkpoint(arg)
    except FileNotFoundError:
        p.error(f"--checkpoint: no such object {arg}")
    except StoreError as e:
        p.error(f"--checkpoint: {e}")
    if not path.is_file():
        p.error(f"--checkpoint: no such file {arg}")
    return path
