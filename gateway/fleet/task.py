"""The per-log fleet task: one recorded cycle through the gateway pipeline, on whichever worker runs it.

    result = replay_log(LogTask(path, unit="SN42"), config_path=None, dbc_path=None)

It reads the log, replays its received frames through the same Pipeline `apugw replay` uses (listen
only: nothing is sent), and returns a plain LogResult: the trend records (/apu/trend, TrendMonitor),
the fault events (/apu/health raised and cleared), the faults active at the end, the fault history's
writes of the log (gateway.fleet.history.HistoryRecorder: the client writes them), counts, the log's
source key (the trend store's, gateway.trend.store.log_source_key) and the worker's peak memory. A log
that cannot be used (unreadable, damaged anywhere, no frames, no unit) comes back with `failure` set
to the reason; the task itself never raises for a bad log, so one log cannot stop the others.

The DBC and configuration are loaded once per worker process (cached by path and modification time):
a task carries paths, never the data, so it is the same few hundred bytes on a laptop or a cluster.
"""

from __future__ import annotations

import hashlib
import os
import resource
import sys
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

from gateway.errors import UsageError

HEALTH_TOPIC = "/apu/health"


@dataclass(frozen=True)
class LogTask:
    """What a worker is told: where the log is, and its unit when the client knows it (--unit-from dir)."""

    path: str
    unit: str | None = None            # None: read it from the log's metadata (apugw.unit)


@dataclass
class LogResult:
    """What a worker sends back for one log (plain values: pickled to the client)."""

    path: str
    unit: str | None = None
    source: str | None = None          # the trend store's source key of the log
    trend_records: list = field(default_factory=list)
    fault_events: list = field(default_factory=list)     # {"t", "kind", "fault", "spn", "fmi", "occurrence_count"}
    active_faults: list = field(default_factory=list)    # latched at the end of the log
    history_calls: list = field(default_factory=list)    # the fault history's writes (gateway.fleet.history)
    frames: int = 0
    vectors: int = 0
    frame_errors: int = 0
    first_t: float | None = None
    last_t: float | None = None
    wall_s: float = 0.0
    cpu_s: float = 0.0                 # this task's CPU time in its worker process
    worker_max_rss_mb: float = 0.0
    worker: str = ""
    failure: str | None = None         # why the log could not be used; None: it was

    @property
    def ok(self) -> bool:
        return self.failure is None


@lru_cache(maxsize=4)
def _inputs(config_path: str | None, dbc_path: str | None, stamp: tuple) -> tuple:
    """(db, config) of this worker process; `stamp` (the files' mtimes) makes an edited file reload."""
    from gateway.config import load_config
    from gateway.contract import load_database
    return load_database(dbc_path), load_config(config_path)


def _mtime(path: str | None) -> float | None:
    try:
        return None if path is None else os.stat(path).st_mtime
    except OSError:
        return None


def load_worker_inputs(config_path: str | None, dbc_path: str | None) -> tuple:
    return _inputs(config_path, dbc_path, (_mtime(config_path), _mtime(dbc_path)))


def unit_from_metadata(path: str) -> str | None:
    """The `unit` entry of the log's `apugw` metadata record (written by `apugw run/replay --unit`).
    Metadata is written before the first chunk: the read stops at the first message."""
    from mcap.records import Message, Metadata
    from gateway.recording.reader import iter_records
    for rec in iter_records(path, []):
        if isinstance(rec, Metadata) and rec.name == "apugw":
            return rec.metadata.get("unit") or None
        if isinstance(rec, Message):
            return None
    return None


def source_key(path: str) -> str:
    """The trend store's key of the log: as `apugw replay --unit` makes it, so the two never count a
    cycle twice (MCAP: sha256 over the raw frames; other formats: over the file's bytes)."""
    from gateway.trend.store import log_source_key
    if path.lower().endswith(".mcap"):
        return log_source_key(path)
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return "file-sha256:" + h.hexdigest()


def _max_rss_mb() -> float:
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss      # kB on Linux, bytes on macOS
    return kb / (1024.0 * 1024.0) if sys.platform == "darwin" else kb / 1024.0


def replay_log(task: LogTask, config_path: str | None = None, dbc_path: str | None = None) -> LogResult:
    """One log -> LogResult (see the module docstring). Never raises for a bad log."""
    wall0, cpu0 = time.perf_counter(), time.process_time()
    res = LogResult(path=task.path, unit=task.unit, worker=f"{os.uname().nodename}:{os.getpid()}")
    try:
        db, cfg = load_worker_inputs(config_path, dbc_path)
        _replay_into(res, task, db, cfg)
    except UsageError as exc:
        res.failure = str(exc)
    except Exception as exc:  # a bug or an unforeseen damage: reported with the log, the fleet goes on
        res.failure = f"{type(exc).__name__}: {exc}"
    if res.failure is not None:
        res.trend_records, res.fault_events, res.active_faults, res.history_calls = [], [], [], []
    res.wall_s = time.perf_counter() - wall0
    res.cpu_s = time.process_time() - cpu0
    res.worker_max_rss_mb = _max_rss_mb()
    return res


def _replay_into(res: LogResult, task: LogTask, db, cfg) -> None:
    from gateway.fleet.history import HistoryRecorder
    from gateway.pipeline import CollectingSink, Pipeline
    from gateway.recording.logfiles import read_frames
    from gateway.trend.store import check_unit
    if res.unit is None:
        res.unit = unit_from_metadata(task.path) if task.path.lower().endswith(".mcap") else None
        if res.unit is None:
            res.failure = "no unit in the log's metadata (apugw.unit); name its folder after the unit " \
                          "and use --unit-from dir"
            return
    check_unit(res.unit)
    sink = CollectingSink(keep_frames=False, topics={HEALTH_TOPIC})
    recorder = HistoryRecorder()
    pipe = Pipeline(db, cfg, sink, listen_only=True, ts_source="recorded", history=recorder, unit=res.unit)
    problems: list = []
    for msg in read_frames(task.path, problems):
        if getattr(msg, "is_rx", True) is False:     # the recorded gateway's own output: as apugw replay
            continue
        if res.first_t is None:
            res.first_t = msg.timestamp
        res.last_t = msg.timestamp
        pipe.on_frame(msg)
        res.frames += 1
    pipe.finish()
    if problems:
        more = f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
        res.failure = f"damaged log: {problems[0]}{more}"
        return
    res.vectors, res.frame_errors = pipe.stats.vectors, pipe.stats.error_total()
    res.trend_records = list(pipe.trend.records)
    res.fault_events = [dict(h["event"], t=h["t"]) for h in sink.records.get(HEALTH_TOPIC, []) if h.get("event")]
    res.active_faults = sorted(pipe.dm1_codes)
    res.history_calls = recorder.calls
    res.source = source_key(task.path)
