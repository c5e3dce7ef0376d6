"""The non-volatile fault history per unit: one SQLite file (WAL), one writer, any number of readers.

    history = FaultHistory("logs/faults.sqlite", "SN1234")        # takes the writer's lock
    codes, freeze = history.memory()                              # the codes and counts to load back
    history.event(t, cycle, "raised", fault=..., spn=..., fmi=..., oc=..., phase=..., record={...})

Schema (the unit serial number is a key, never SQL text)::

    events(id, unit, cycle, t REAL, kind, fault, spn, fmi, oc, phase, source_address, record JSON)
        kind: raised | cleared | clear_request | cycle_end
    codes(unit, fault, spn, fmi, count, active, PRIMARY KEY (unit, fault))   the memory as it stands
    freeze_frames(unit, fault, t, cycle, record JSON, PRIMARY KEY (unit, fault))
    cycles(unit, cycle, start_t, end_t, summary JSON, PRIMARY KEY (unit, cycle))
    sources(unit, source, first_cycle, PRIMARY KEY (unit, source))   logs written by `apugw fleet`

Every change is one transaction (BEGIN IMMEDIATE ... COMMIT) holding the event and the state it
changes, so a process killed at any instant leaves the file as it was before or after that change:
WAL's journal rolls back a half-written transaction on the next open (kill -9 loses at most the
record being written; synchronous = NORMAL risks the last commits only on a power loss, never the
file). One writer per file: an exclusive lock on `<file>.lock` (fcntl), held while the history is
open for writing; a second gateway on the same file is told so instead of interleaving.
"""

from __future__ import annotations

import fcntl
import json
import sqlite3
from pathlib import Path

from gateway.errors import UsageError
from gateway.maintenance.memory import Code

DEFAULT_HISTORY = Path("logs") / "faults.sqlite"

_DDL = """
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY, unit TEXT NOT NULL, cycle INTEGER NOT NULL, t REAL NOT NULL, kind TEXT NOT NULL,
    fault TEXT, spn INTEGER, fmi INTEGER, oc INTEGER, phase TEXT, source_address INTEGER, record TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS events_unit ON events (unit, id);
CREATE TABLE IF NOT EXISTS codes (
    unit TEXT NOT NULL, fault TEXT NOT NULL, spn INTEGER NOT NULL, fmi INTEGER NOT NULL, count INTEGER NOT NULL,
    active INTEGER NOT NULL, PRIMARY KEY (unit, fault));
CREATE TABLE IF NOT EXISTS freeze_frames (
    unit TEXT NOT NULL, fault TEXT NOT NULL, t REAL NOT NULL, cycle INTEGER NOT NULL, record TEXT NOT NULL,
    PRIMARY KEY (unit, fault));
CREATE TABLE IF NOT EXISTS cycles (
    unit TEXT NOT NULL, cycle INTEGER NOT NULL, start_t REAL, end_t REAL, summary TEXT NOT NULL,
    PRIMARY KEY (unit, cycle));
CREATE TABLE IF NOT EXISTS sources (
    unit TEXT NOT NULL, source TEXT NOT NULL, first_cycle INTEGER NOT NULL, PRIMARY KEY (unit, source))
"""


def _dumps(obj) -> str:
    return json.dumps(obj, allow_nan=False, default=float)


class FaultHistory:
    """The history of one unit in a SQLite file (writer when `write`, else a reader)."""

    def __init__(self, path: str | Path, unit: str, write: bool = True, busy_timeout_s: float = 10.0):
        from gateway.trend.store import check_unit
        self.path, self.unit = Path(path), check_unit(unit)
        self._lock = None
        if not write and not self.path.is_file():
            raise UsageError(f"{self.path}: no fault history here (give --history, or run/replay with --unit)")
        try:
            if write:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._take_lock()
            self.db = sqlite3.connect(str(self.path), timeout=busy_timeout_s, isolation_level=None)
            mode = self.db.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise UsageError(f"{self.path}: cannot use WAL journal mode (got {mode}); use a local file system")
            self.db.execute("PRAGMA synchronous = NORMAL")
            if write:
                with self._tx() as db:
                    for stmt in _DDL.split(";"):
                        if stmt.strip():
                            db.execute(stmt)
        except sqlite3.DatabaseError as exc:
            self._release()
            raise UsageError(f"{self.path}: not a usable fault history: {exc}") from None
        except OSError as exc:
            self._release()
            raise UsageError(f"{self.path}: cannot open the fault history: {exc.strerror or exc}") from None

    def _take_lock(self) -> None:
        fh = open(str(self.path) + ".lock", "a+")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            raise UsageError(f"{self.path}: the fault history is open by another gateway (one writer per file)")
        self._lock = fh

    def _release(self) -> None:
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    class _Tx:
        def __init__(self, db):
            self.db = db

        def __enter__(self):
            self.db.execute("BEGIN IMMEDIATE")
            return self.db

        def __exit__(self, exc_type, exc, tb):
            self.db.execute("COMMIT" if exc_type is None else "ROLLBACK")
            return False

    def _tx(self) -> "FaultHistory._Tx":
        return FaultHistory._Tx(self.db)

    def use_unit(self, unit: str) -> None:
        """The unit the next reads and writes are of: one writer (one lock) serving many units, as
        `apugw fleet`'s client does."""
        from gateway.trend.store import check_unit
        self.unit = check_unit(unit)

    # -- writing ------------------------------------------------------------------------------
    def add_source(self, source: str, first_cycle: int) -> None:
        """Remember that the log `source` (the trend store's key of it) is in the history from first_cycle on."""
        with self._tx() as db:
            db.execute("INSERT OR IGNORE INTO sources VALUES (?, ?, ?)", (self.unit, source, int(first_cycle)))

    def next_cycle(self) -> int:
        row = self.db.execute("SELECT MAX(cycle) FROM events WHERE unit = ?", (self.unit,)).fetchone()
        row2 = self.db.execute("SELECT MAX(cycle) FROM cycles WHERE unit = ?", (self.unit,)).fetchone()
        return max(row[0] or 0, row2[0] or 0) + 1

    def event(self, t: float, cycle: int, kind: str, record: dict, code: Code | None = None,
              phase: str | None = None, source_address: int | None = None, freeze: dict | None = None,
              erase: list[str] = ()) -> None:
        """One event and the memory's change with it, in one transaction: `code` upserted, the codes
        named in `erase` deleted (with their freeze frames), `freeze` kept for code.fault."""
        with self._tx() as db:
            db.execute("INSERT INTO events (unit, cycle, t, kind, fault, spn, fmi, oc, phase, source_address, record) "
                       "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                       (self.unit, cycle, t, kind, record.get("fault"), record.get("spn"), record.get("fmi"),
                        record.get("occurrence_count"), phase, source_address, _dumps(record)))
            if code is not None:
                db.execute("INSERT INTO codes VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT (unit, fault) DO UPDATE SET "
                           "count = excluded.count, active = excluded.active, spn = excluded.spn, fmi = excluded.fmi",
                           (self.unit, code.fault, code.spn, code.fmi, code.count, int(code.active)))
            if freeze is not None and code is not None:
                db.execute("INSERT OR IGNORE INTO freeze_frames VALUES (?, ?, ?, ?, ?)",
                           (self.unit, code.fault, t, cycle, _dumps(freeze)))
            for f in erase:
                db.execute("DELETE FROM codes WHERE unit = ? AND fault = ?", (self.unit, f))
                db.execute("DELETE FROM freeze_frames WHERE unit = ? AND fault = ?", (self.unit, f))

    def end_cycle(self, cycle: int, summary: dict) -> None:
        """The cycle's summary, and every code of the unit no longer active (as the memory now holds)."""
        with self._tx() as db:
            db.execute("INSERT OR REPLACE INTO cycles VALUES (?, ?, ?, ?, ?)",
                       (self.unit, cycle, summary.get("start_t"), summary.get("end_t"), _dumps(summary)))
            db.execute("UPDATE codes SET active = 0 WHERE unit = ?", (self.unit,))
            db.execute("INSERT INTO events (unit, cycle, t, kind, record) VALUES (?, ?, ?, 'cycle_end', ?)",
                       (self.unit, cycle, summary.get("end_t") or 0.0, _dumps({"faults": len(summary["faults"]),
                                "text": f"cycle ended ({summary.get('ended_by')}), {len(summary['faults'])} fault(s) "
                                        "active in it"})))

    # -- reading ------------------------------------------------------------------------------
    def memory(self) -> tuple[list[Code], dict]:
        """The codes with their counts (as stored) and the freeze-frame records, to load back."""
        codes = [Code(r[0], r[1], r[2], r[3], bool(r[4])) for r in self.db.execute(
            "SELECT fault, spn, fmi, count, active FROM codes WHERE unit = ? ORDER BY spn", (self.unit,))]
        freeze = {r[0]: json.loads(r[1]) for r in self.db.execute(
            "SELECT fault, record FROM freeze_frames WHERE unit = ?", (self.unit,))}
        return codes, freeze

    def events(self) -> list[dict]:
        cols = ("id", "cycle", "t", "kind", "fault", "spn", "fmi", "oc", "phase", "source_address", "record")
        out = []
        for r in self.db.execute(f"SELECT {', '.join(cols)} FROM events WHERE unit = ? ORDER BY id", (self.unit,)):
            d = dict(zip(cols, r))
            d["record"] = json.loads(d["record"])
            out.append(d)
        return out

    def cycles(self) -> list[dict]:
        return [dict(json.loads(r[1]), cycle=r[0]) for r in self.db.execute(
            "SELECT cycle, summary FROM cycles WHERE unit = ? ORDER BY cycle", (self.unit,))]

    def has_source(self, source: str) -> bool:
        """Whether the log `source` was written into this unit's history (by add_source)."""
        return self.db.execute("SELECT 1 FROM sources WHERE unit = ? AND source = ?",
                               (self.unit, source)).fetchone() is not None

    def integrity_ok(self) -> bool:
        return self.db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"

    def close(self) -> None:
        try:
            self.db.close()
        finally:
            self._release()

    def __enter__(self) -> "FaultHistory":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
