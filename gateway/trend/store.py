"""The trend store: every unit's per-cycle trend records in one SQLite file (standard library sqlite3).

    store = TrendStore("logs/trend.sqlite")
    n_new = store.add("SN1234", records, source="sha256:...")   # idempotent per (unit, source, kind, t)
    n_new = store.add_log("SN1234", "logs/run.mcap")            # reads /apu/trend from the log
    rows = store.records("SN1234")                             # time order, each the record dict

Schema (one file, WAL journal, busy timeout; the unit serial number is a key, not a table name, so a
serial number never reaches SQL text)::

    units(unit TEXT PRIMARY KEY, first_added REAL)
    sources(unit, source, added REAL, n_records, PRIMARY KEY (unit, source))
    records(id INTEGER PRIMARY KEY, unit, source, kind, t REAL, record TEXT (JSON),
            UNIQUE (unit, source, kind, t))

Every add is one transaction (BEGIN IMMEDIATE ... COMMIT): a writer killed mid-way leaves either all
of its records or none (SQLite's journal rolls the rest back on the next open), and two writers at
once are serialised by SQLite's lock, the second waiting up to `busy_timeout_s`. A log added twice
has the same source key and its records the same (kind, t), so nothing is counted twice.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import time
from pathlib import Path
from typing import Iterable

from gateway.errors import UsageError

DEFAULT_STORE = Path("logs") / "trend.sqlite"
SCHEMA_VERSION = 1

_DDL = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT);
CREATE TABLE IF NOT EXISTS units (unit TEXT PRIMARY KEY, first_added REAL NOT NULL);
CREATE TABLE IF NOT EXISTS sources (
    unit TEXT NOT NULL REFERENCES units(unit), source TEXT NOT NULL, added REAL NOT NULL,
    n_records INTEGER NOT NULL, PRIMARY KEY (unit, source));
CREATE TABLE IF NOT EXISTS records (
    id INTEGER PRIMARY KEY, unit TEXT NOT NULL REFERENCES units(unit), source TEXT NOT NULL,
    kind TEXT NOT NULL, t REAL NOT NULL, record TEXT NOT NULL, UNIQUE (unit, source, kind, t));
CREATE INDEX IF NOT EXISTS records_unit_t ON records (unit, t);
"""


def check_unit(unit: str) -> str:
    u = (unit or "").strip()
    if not u or len(u) > 64 or any(c.isspace() or not c.isprintable() for c in u):
        raise UsageError(f"--unit {unit!r}: give the APU serial number (1-64 printable characters, no spaces)")
    return u


def log_source_key(mcap_path: str | Path) -> str:
    """Source key of a log: sha256 over its raw CAN frames (/can/frames payloads in order), so the same
    recording under another name, or re-written, is recognised; a log without frames: its file bytes."""
    from gateway.recording.reader import iter_json
    h = hashlib.sha256()
    n = 0
    for fr in iter_json(mcap_path, "/can/frames"):
        h.update(b"%r,%d,%s,%s;" % (fr.get("t"), fr.get("id", 0), str(fr.get("data", "")).encode(),
                                   str(fr.get("dir", "")).encode()))
        n += 1
    if n == 0:
        with open(mcap_path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        return "file-sha256:" + h.hexdigest()
    return "frames-sha256:" + h.hexdigest()


class TrendStore:
    """One SQLite file holding the trend records of any number of units."""

    def __init__(self, path: str | Path = DEFAULT_STORE, busy_timeout_s: float = 30.0):
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # isolation_level=None: we issue BEGIN/COMMIT ourselves (one explicit transaction per add)
            self.db = sqlite3.connect(str(self.path), timeout=busy_timeout_s, isolation_level=None)
            self.db.execute(f"PRAGMA busy_timeout = {int(busy_timeout_s * 1000)}")
            mode = self.db.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise UsageError(f"{self.path}: cannot use WAL journal mode (got {mode}); use a local file system")
            self.db.execute("PRAGMA synchronous = NORMAL")   # WAL + NORMAL: durable at checkpoints, never corrupt
            self.db.execute("PRAGMA foreign_keys = ON")
            with self._transaction():
                for stmt in _DDL.strip().split(";"):
                    if stmt.strip():
                        self.db.execute(stmt)
                self.db.execute("INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        except sqlite3.DatabaseError as exc:
            raise UsageError(f"{self.path}: not a usable trend store: {exc}") from None

    # -- transactions -------------------------------------------------------------------------
    class _Tx:
        def __init__(self, db: sqlite3.Connection):
            self.db = db

        def __enter__(self):
            self.db.execute("BEGIN IMMEDIATE")   # take the write lock now: no upgrade deadlock later
            return self.db

        def __exit__(self, exc_type, exc, tb):
            if exc_type is None:
                self.db.execute("COMMIT")
            else:
                self.db.execute("ROLLBACK")
            return False

    def _transaction(self) -> "TrendStore._Tx":
        return TrendStore._Tx(self.db)

    # -- writing ------------------------------------------------------------------------------
    def add(self, unit: str, records: Iterable[dict], source: str) -> int:
        """Add `records` (the /apu/trend dicts) of one source; returns how many were new."""
        unit = check_unit(unit)
        rows = []
        for r in records:
            if not isinstance(r, dict) or not isinstance(r.get("t"), (int, float)):
                raise UsageError(f"trend record without a numeric 't': {str(r)[:80]}")
            rows.append((unit, source, str(r.get("kind", "run")), float(r["t"]),
                         json.dumps(r, sort_keys=True, allow_nan=False)))
        now = time.time()
        with self._transaction() as db:
            db.execute("INSERT OR IGNORE INTO units VALUES (?, ?)", (unit, now))
            before = db.total_changes
            db.executemany("INSERT OR IGNORE INTO records (unit, source, kind, t, record) VALUES (?, ?, ?, ?, ?)",
                           rows)
            n_new = db.total_changes - before
            db.execute("INSERT INTO sources VALUES (?, ?, ?, ?) ON CONFLICT (unit, source) DO UPDATE SET "
                       "n_records = n_records + excluded.n_records", (unit, source, now, n_new))
        return n_new

    def add_log(self, unit: str, mcap_path: str | Path) -> int:
        """Add the /apu/trend records of one MCAP log (source key: log_source_key)."""
        from gateway.recording.reader import iter_json
        p = Path(mcap_path)
        if not p.is_file():
            raise UsageError(f"{p}: no such log file")
        records = list(iter_json(p, "/apu/trend"))
        return self.add(unit, records, log_source_key(p))

    # -- reading ------------------------------------------------------------------------------
    def records(self, unit: str, kind: str | None = "run") -> list[dict]:
        """The unit's records in time order (kind None: every kind)."""
        unit = check_unit(unit)
        if kind is None:
            cur = self.db.execute("SELECT record FROM records WHERE unit = ? ORDER BY t, id", (unit,))
        else:
            cur = self.db.execute("SELECT record FROM records WHERE unit = ? AND kind = ? ORDER BY t, id",
                                  (unit, kind))
        return [json.loads(r[0]) for r in cur]

    def units(self) -> list[str]:
        return [r[0] for r in self.db.execute("SELECT unit FROM units ORDER BY unit")]

    def sources(self, unit: str) -> list[tuple[str, int]]:
        return [(r[0], int(r[1])) for r in
                self.db.execute("SELECT source, n_records FROM sources WHERE unit = ? ORDER BY added", (unit,))]

    def integrity_ok(self) -> bool:
        return self.db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> "TrendStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
