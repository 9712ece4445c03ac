"""Job state in SQLite (WAL) inside the home folder: jobs, their progress events, idempotency keys.

One connection guarded by a lock: the service's writes are tiny (a row per progress update), and
a single writer can never see "database is locked".
"""

from __future__ import annotations

import builtins
import json
import sqlite3
import threading
import time
from pathlib import Path

from api.errors import ApiError
from schemas.job import JobState

SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    spec TEXT NOT NULL,
    spec_sha256 TEXT NOT NULL,
    state TEXT NOT NULL,
    created_at REAL NOT NULL,
    started_at REAL,
    finished_at REAL,
    attempted INTEGER NOT NULL DEFAULT 0,
    accepted INTEGER NOT NULL DEFAULT 0,
    rejected INTEGER NOT NULL DEFAULT 0,
    discarded INTEGER NOT NULL DEFAULT 0,
    demos_per_minute REAL NOT NULL DEFAULT 0,
    error TEXT,
    version TEXT,
    idempotency_key TEXT UNIQUE
);
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id TEXT NOT NULL REFERENCES jobs(id),
    created_at REAL NOT NULL,
    type TEXT NOT NULL,
    data TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS events_job ON events(job_id, id);
"""

COLUMNS = (
    "id",
    "spec",
    "spec_sha256",
    "state",
    "created_at",
    "started_at",
    "finished_at",
    "attempted",
    "accepted",
    "rejected",
    "discarded",
    "demos_per_minute",
    "error",
    "version",
    "idempotency_key",
)

# Columns added after the first schema: name -> declaration.
ADDED_COLUMNS = {"discarded": "INTEGER NOT NULL DEFAULT 0"}


class KeyConflict(ApiError):
    """An Idempotency-Key reused with a different request body."""


class JobDB:
    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._con = sqlite3.connect(path, check_same_thread=False, isolation_level=None, timeout=30)
        self._con.execute("PRAGMA journal_mode=WAL")
        self._con.execute("PRAGMA synchronous=NORMAL")
        self._con.executescript(SCHEMA)
        # A database made before a column existed gets it (SQLite adds it with its default).
        have = {r[1] for r in self._con.execute("PRAGMA table_info(jobs)")}
        for name, decl in ADDED_COLUMNS.items():
            if name not in have:
                self._con.execute(f"ALTER TABLE jobs ADD COLUMN {name} {decl}")

    def close(self) -> None:
        with self._lock:
            self._con.close()

    def _row(self, row) -> dict:
        d = dict(zip(COLUMNS, row))
        d["spec"] = json.loads(d["spec"])
        return d

    def insert_job(self, job_id: str, spec: dict, spec_sha256: str, key: str | None) -> tuple[dict, bool]:
        """Create a queued job, or return the existing one for the same Idempotency-Key (created=False)."""
        with self._lock:
            if key is not None:
                row = self._con.execute(
                    f"SELECT {','.join(COLUMNS)} FROM jobs WHERE idempotency_key=?", (key,)
                ).fetchone()
                if row is not None:
                    job = self._row(row)
                    if job["spec_sha256"] != spec_sha256:
                        raise KeyConflict(key)
                    return job, False
            now = time.time()
            self._con.execute("BEGIN IMMEDIATE")
            try:
                self._con.execute(
                    "INSERT INTO jobs (id, spec, spec_sha256, state, created_at, idempotency_key) VALUES (?,?,?,?,?,?)",
                    (job_id, json.dumps(spec), spec_sha256, JobState.QUEUED.value, now, key),
                )
                self._con.execute(
                    "INSERT INTO events (job_id, created_at, type, data) VALUES (?,?,?,?)",
                    (job_id, now, "state", json.dumps({"state": JobState.QUEUED.value})),
                )
                self._con.execute("COMMIT")
            except BaseException:
                self._con.execute("ROLLBACK")
                raise
        return self.existing(job_id), True

    def get(self, job_id: str) -> dict | None:
        with self._lock:
            row = self._con.execute(f"SELECT {','.join(COLUMNS)} FROM jobs WHERE id=?", (job_id,)).fetchone()
        return None if row is None else self._row(row)

    def existing(self, job_id: str) -> dict:
        """The row of a job known to exist (jobs are never deleted)."""
        job = self.get(job_id)
        if job is None:
            raise KeyError(job_id)
        return job

    def list(self, limit: int = 100, offset: int = 0, state: str | None = None) -> builtins.list[dict]:
        q = f"SELECT {','.join(COLUMNS)} FROM jobs"
        args: tuple = ()
        if state:
            q += " WHERE state=?"
            args = (state,)
        q += " ORDER BY created_at DESC, id LIMIT ? OFFSET ?"
        with self._lock:
            rows = self._con.execute(q, args + (limit, offset)).fetchall()
        return [self._row(r) for r in rows]

    def in_states(self, states: tuple[str, ...]) -> builtins.list[dict]:
        with self._lock:
            rows = self._con.execute(
                f"SELECT {','.join(COLUMNS)} FROM jobs WHERE state IN ({','.join('?' * len(states))}) "
                "ORDER BY created_at, id",
                states,
            ).fetchall()
        return [self._row(r) for r in rows]

    def update(self, job_id: str, event: str | None = None, expect: tuple[str, ...] | None = None, **fields) -> bool:
        """Set columns (and log an event with them) atomically; with `expect`, only from those states."""
        sets = ", ".join(f"{k}=?" for k in fields)
        q = f"UPDATE jobs SET {sets} WHERE id=?"
        args = tuple(fields.values()) + (job_id,)
        if expect:
            q += f" AND state IN ({','.join('?' * len(expect))})"
            args += tuple(expect)
        with self._lock:
            self._con.execute("BEGIN IMMEDIATE")
            try:
                changed = self._con.execute(q, args).rowcount > 0
                if changed and event:
                    self._con.execute(
                        "INSERT INTO events (job_id, created_at, type, data) VALUES (?,?,?,?)",
                        (job_id, time.time(), event, json.dumps(fields)),
                    )
                self._con.execute("COMMIT")
            except BaseException:
                self._con.execute("ROLLBACK")
                raise
        return changed

    def add_event(self, job_id: str, type_: str, data: dict) -> None:
        with self._lock:
            self._con.execute(
                "INSERT INTO events (job_id, created_at, type, data) VALUES (?,?,?,?)",
                (job_id, time.time(), type_, json.dumps(data)),
            )

    def has_event(self, job_id: str, type_: str) -> bool:
        with self._lock:
            row = self._con.execute(
                "SELECT 1 FROM events WHERE job_id=? AND type=? LIMIT 1", (job_id, type_)
            ).fetchone()
        return row is not None

    def events(self, job_id: str, after: int = 0, limit: int = 1000) -> builtins.list[dict]:
        with self._lock:
            rows = self._con.execute(
                "SELECT id, created_at, type, data FROM events WHERE job_id=? AND id>? ORDER BY id LIMIT ?",
                (job_id, after, limit),
            ).fetchall()
        return [{"id": r[0], "created_at": r[1], "type": r[2], "data": json.loads(r[3])} for r in rows]
