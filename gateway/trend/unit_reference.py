"""The units' healthy history for the diagnosis' reference, in the trend store's SQLite file.

One row per (unit, cycle source): the cycle's CycleReference (means of the health estimates and the
operating point over its settled steady running), added only for a cycle in which no fault was raised,
so a fault that persists over consecutive cycles never becomes the unit's normal. The newest
max_cycles healthy cycles make the unit's history (a slow degradation across many cycles is the trend
forecasts' to follow; it is absorbed here only as fast as healthy cycles replace old ones).

    with UnitReferenceStore("logs/trend.sqlite") as st:
        history = st.history("SN42")                 # UnitHistory for Pipeline(unit_history=...)
        st.add("SN42", source, record)               # after a healthy cycle
"""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path

from gateway.diagnosis.reference import CycleReference, UnitHistory
from gateway.errors import UsageError

SCHEMA = """
CREATE TABLE IF NOT EXISTS unit_reference (
    unit TEXT NOT NULL,
    source TEXT NOT NULL,
    added REAL NOT NULL,
    record TEXT NOT NULL,
    PRIMARY KEY (unit, source)
)"""


class UnitReferenceStore:
    """SQLite rows of healthy CycleReference records per unit (WAL; one writer at a time)."""

    def __init__(self, path: str | Path, max_cycles: int = 10):
        self.path = Path(path)
        self.max_cycles = int(max_cycles)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.db = sqlite3.connect(str(self.path), timeout=10.0)
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute(SCHEMA)
            self.db.commit()
        except sqlite3.DatabaseError as exc:
            raise UsageError(f"{self.path}: not a usable trend store ({exc})") from None

    def __enter__(self) -> "UnitReferenceStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.db.close()

    def history(self, unit: str) -> UnitHistory:
        rows = self.db.execute("SELECT record FROM unit_reference WHERE unit = ? ORDER BY added DESC, source DESC "
                               "LIMIT ?", (unit, self.max_cycles)).fetchall()
        return UnitHistory(unit, [CycleReference.from_dict(json.loads(r[0])) for r in reversed(rows)])

    def add(self, unit: str, source: str, record: CycleReference, added: float | None = None) -> bool:
        """Store a healthy cycle's record (once per source). True if it was new."""
        cur = self.db.execute("INSERT OR IGNORE INTO unit_reference (unit, source, added, record) VALUES (?, ?, ?, ?)",
                              (unit, source, time.time() if added is None else float(added),
                               json.dumps(record.as_dict())))
        self.db.commit()
        return cur.rowcount == 1


def load_history(path: str | Path, unit: str | None) -> UnitHistory | None:
    """The unit's history from the store at path (None without a unit: a new unit each run)."""
    if not unit:
        return None
    with UnitReferenceStore(path) as st:
        return st.history(unit)


def remember_cycle(path: str | Path, unit: str, source: str, diagnoser) -> str:
    """After a run: its CycleReference into the unit's history if no fault was raised in it. A line to print."""
    raised = sorted(diagnoser.alarms.raised_in_run)
    if raised:
        return f"cycle not added to unit {unit}'s healthy history: {', '.join(raised)} raised in it"
    record = diagnoser.reference.cycle_record()
    if record is None:
        return f"cycle not added to unit {unit}'s healthy history: too little settled steady running"
    with UnitReferenceStore(path) as st:
        new = st.add(unit, source, record)
        n = len(st.history(unit).cycles)
    return (f"cycle added to unit {unit}'s healthy history ({n} cycle(s))" if new
            else f"cycle already in unit {unit}'s healthy history ({n} cycle(s))")
