"""The trend store: every unit's per-cycle trend records in one SQLite file (standard library sqlite3).

    store = TrendStore("logs/trend.sqlite")
    n_new = store.add("SN1234", records, source="sha256:...")   # idempotent per (unit, source, kind, t)
    n_new = store.add_log("SN1234", "logs/run.mcap")            # reads /apu/trend from the log
    n_new = store.add("SN1234", records, source, key=CycleKey(7, "given"))   # cycle 7 of the unit
    rows = store.records("SN1234")                             # cycle order, each the record dict
    rows = store.keyed_records("SN1234")                       # [(record, source, CycleKey)]

Schema (one file, WAL journal, busy timeout; the unit serial number is a key, not a table name, so a
serial number never reaches SQL text)::

    units(unit TEXT PRIMARY KEY, first_added REAL)
    sources(unit, source, added REAL, n_records, cycle_key REAL, key_basis TEXT,
            PRIMARY KEY (unit, source))
    records(id INTEGER PRIMARY KEY, unit, source, kind, t REAL, record TEXT (JSON),
            UNIQUE (unit, source, kind, t))

Every add is one transaction (BEGIN IMMEDIATE ... COMMIT): a writer killed mid-way leaves either all
of its records or none (SQLite's journal rolls the rest back on the next open), and two writers at
once are serialised by SQLite's lock, the second waiting up to `busy_timeout_s`. A log added twice
has the same source key and its records the same (kind, t), so nothing is counted twice.

Cycle order (gateway.trend.cycles): each source (log) has a cycle key, set when it is first added and
kept: the log's absolute start time, else the order given (key=CycleKey(N, "given")), else the file's
recorded start, else after the unit's newest cycle. A unit's records are ordered by their source's key,
then by when the source was added, then by the record's time within its log. A store of schema 1
(ordered by the record's time) is migrated on open: its sources keep the order they were added in.
"""

from __future__ import annotations

import hashlib
import json
import math
import sqlite3
import time
from pathlib import Path
from typing import Iterable

from gateway.errors import UsageError
from gateway.trend.cycles import (CycleKey, first_frame_time, is_absolute, log_cycle_key, recorded_start,
                                  records_cycle_key)

DEFAULT_STORE = Path("logs") / "trend.sqlite"
SCHEMA_VERSION = 2

_DDL = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT);
CREATE TABLE IF NOT EXISTS units (unit TEXT PRIMARY KEY, first_added REAL NOT NULL);
CREATE TABLE IF NOT EXISTS sources (
    unit TEXT NOT NULL REFERENCES units(unit), source TEXT NOT NULL, added REAL NOT NULL,
    n_records INTEGER NOT NULL, cycle_key REAL, key_basis TEXT, PRIMARY KEY (unit, source));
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


def log_key(path, given: float | None = None) -> CycleKey | None:
    """The cycle key of a log file (gateway.trend.cycles.log_cycle_key on its first frame and its
    recorded start)."""
    try:
        first = first_frame_time(path)
    except UsageError:
        first = None
    needs_start = given is None and not is_absolute(first)      # the file's recorded start: the last resort
    return log_cycle_key(first, given, recorded_start(path) if needs_start else None)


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
                self._migrate()
                self.db.execute("INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        except sqlite3.DatabaseError as exc:
            raise UsageError(f"{self.path}: not a usable trend store: {exc}") from None

    def _migrate(self) -> None:
        """Schema 1 -> 2: the sources get their cycle key (the order they were added in)."""
        cols = [r[1] for r in self.db.execute("PRAGMA table_info(sources)")]
        if "cycle_key" not in cols:
            self.db.execute("ALTER TABLE sources ADD COLUMN cycle_key REAL")
            self.db.execute("ALTER TABLE sources ADD COLUMN key_basis TEXT")
            self.db.execute("UPDATE sources SET cycle_key = added, key_basis = 'appended'")
            self.db.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION),))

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
    def add(self, unit: str, records: Iterable[dict], source: str, key: CycleKey | None = None) -> int:
        """Add `records` (the /apu/trend dicts) of one source; returns how many were new.

        key: the source's place in the unit's cycles (gateway.trend.cycles); None: the records' own time
        when it is absolute, else after the unit's newest cycle. A source already in the store keeps the
        key it was first added with."""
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
            key = self._new_key(db, unit, source, key, rows)
            before = db.total_changes
            db.executemany("INSERT OR IGNORE INTO records (unit, source, kind, t, record) VALUES (?, ?, ?, ?, ?)",
                           rows)
            n_new = db.total_changes - before
            db.execute("INSERT INTO sources VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT (unit, source) DO UPDATE SET "
                       "n_records = n_records + excluded.n_records",
                       (unit, source, now, n_new, key.value if key else None, key.basis if key else None))
        return n_new

    def _new_key(self, db, unit: str, source: str, key: CycleKey | None, rows: list) -> CycleKey | None:
        """The key of a source not yet in the store (None for one that is: it keeps its own)."""
        if db.execute("SELECT 1 FROM sources WHERE unit = ? AND source = ?", (unit, source)).fetchone():
            return None
        if key is None:
            key = records_cycle_key(json.loads(r[4]) for r in rows)
        if key is not None and key.basis == "given":
            other = db.execute("SELECT source FROM sources WHERE unit = ? AND key_basis = 'given' AND cycle_key = ?",
                               (unit, key.value)).fetchone()
            if other:
                raise UsageError(f"--cycle {key.value:g}: cycle {key.value:g} of {unit} is already {other[0]}")
        if key is None:
            top = db.execute("SELECT MAX(cycle_key) FROM sources WHERE unit = ?", (unit,)).fetchone()[0]
            key = CycleKey(0.0 if top is None else math.floor(top) + 1.0, "appended")
        return key

    def source_key(self, unit: str, source: str) -> CycleKey | None:
        """The cycle key of a source already in the store (None: not there)."""
        row = self.db.execute("SELECT cycle_key, key_basis FROM sources WHERE unit = ? AND source = ?",
                              (check_unit(unit), source)).fetchone()
        return None if row is None or row[0] is None else CycleKey(float(row[0]), row[1])

    def add_log(self, unit: str, mcap_path: str | Path) -> int:
        """Add the /apu/trend records of one MCAP log (source key: log_source_key)."""
        from gateway.recording.reader import iter_json
        p = Path(mcap_path)
        if not p.is_file():
            raise UsageError(f"{p}: no such log file")
        records = list(iter_json(p, "/apu/trend"))
        return self.add(unit, records, log_source_key(p), key=log_key(p))

    # -- reading ------------------------------------------------------------------------------
    def records(self, unit: str, kind: str | None = "run") -> list[dict]:
        """The unit's records in cycle order (kind None: every kind)."""
        return [rec for rec, _, _ in self.keyed_records(unit, kind)]

    def keyed_records(self, unit: str, kind: str | None = "run") -> list[tuple[dict, str, CycleKey | None]]:
        """[(record, source, its cycle key)] of the unit in cycle order (module docstring)."""
        unit = check_unit(unit)
        sql = ("SELECT r.record, r.source, s.cycle_key, s.key_basis FROM records r JOIN sources s "
               "ON s.unit = r.unit AND s.source = r.source WHERE r.unit = ?"
               + ("" if kind is None else " AND r.kind = ?")
               + " ORDER BY s.cycle_key, s.added, r.t, r.id")
        cur = self.db.execute(sql, (unit,) if kind is None else (unit, kind))
        return [(json.loads(rec), src, None if k is None else CycleKey(float(k), b)) for rec, src, k, b in cur]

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
