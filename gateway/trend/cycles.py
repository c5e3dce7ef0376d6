"""The cycle key: where a log's cycles sit in a unit's series, without trusting the log's own clock.

    key = log_cycle_key(first_frame_t, given=None, recorded_start=None)   # -> CycleKey or None

Rule, first that applies:

1. "log_start": the log's first frame time, when it is absolute (a Unix time after 2000-01-01, as a
   live recording's bus timestamps are): the key is that time [s].
2. "given": the order the user gave (`apugw trend add` in argument order, `--cycle N` for the number of
   the first; the store's `add(..., key=CycleKey(N, "given"))`): the key is N.
3. "recorded_start": the file's recorded start (an ASC header's `date`, an MCAP log's
   `apugw.start_time_unix` metadata) [Unix s].
4. None: the store appends the log after the unit's newest cycle ("appended").

A unit's cycles are ordered by key (one number: numbered cycles, small, sort before dated ones), then by
when they were added; the records of one log by their own time (within one log its clock is consistent).
Logs whose clocks start at 0 (simulators, bench tools) therefore keep the order they were given in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

# A time after this (2000-01-01T00:00:00Z) is taken as a Unix time, not a time since the log began.
ABSOLUTE_AFTER_S = 946684800.0
BASES = ("log_start", "given", "recorded_start", "appended")


@dataclass(frozen=True)
class CycleKey:
    value: float
    basis: str          # one of BASES

    def __post_init__(self) -> None:
        if self.basis not in BASES or not math.isfinite(self.value):
            raise ValueError(f"cycle key {self.value!r} ({self.basis!r}): a finite number and one of {BASES}")


def is_absolute(t) -> bool:
    return isinstance(t, (int, float)) and math.isfinite(t) and t >= ABSOLUTE_AFTER_S


def log_cycle_key(first_frame_t: float | None, given: float | None = None,
                  recorded_start: float | None = None) -> CycleKey | None:
    """The key by the rule of the module docstring (None: append)."""
    if is_absolute(first_frame_t):
        return CycleKey(float(first_frame_t), "log_start")
    if given is not None:
        return CycleKey(float(given), "given")
    if is_absolute(recorded_start):
        return CycleKey(float(recorded_start), "recorded_start")
    return None


def records_cycle_key(records) -> CycleKey | None:
    """Key of records without their log: the earliest start or record time when absolute, else None."""
    ts = [r.get(k) for r in records for k in ("t_start", "t")]
    ts = [t for t in ts if isinstance(t, (int, float)) and math.isfinite(t)]
    return CycleKey(float(min(ts)), "log_start") if ts and is_absolute(min(ts)) else None


def first_frame_time(path) -> float | None:
    """Timestamp of the first frame of a recorded log (any format gateway.recording.logfiles reads)."""
    from gateway.recording.logfiles import read_frames
    for msg in read_frames(path, []):
        return float(msg.timestamp)
    return None


_ASC_DATE_FORMATS = ("%a %b %d %H:%M:%S.%f %Y", "%a %b %d %I:%M:%S.%f %p %Y", "%a %b %d %H:%M:%S %Y",
                     "%a %b %d %I:%M:%S %p %Y")


def asc_date(text: str) -> float | None:
    """An ASC header's date (local time, as Vector and python-can write it: "Mon Dec 21 01:29:10.18 2026",
    with or without am/pm) as a Unix time; None when unreadable."""
    from datetime import datetime
    for f in _ASC_DATE_FORMATS:
        try:
            return datetime.strptime(text, f).timestamp()
        except ValueError:
            continue
    return None


def recorded_start(path) -> float | None:
    """The file's recorded start [Unix s]: an .asc header's `date`, an .mcap's apugw start_time_unix."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".asc":
        with p.open("r", errors="replace") as fh:
            for _, line in zip(range(50), fh):
                if line.lower().startswith("date "):
                    return asc_date(line[5:].strip())
        return None
    if suffix == ".mcap":
        from gateway.recording.reader import summary
        v = summary(p)["metadata"].get("apugw", {}).get("start_time_unix")
        try:
            return float(v) if v is not None else None
        except ValueError:
            return None
    return None
