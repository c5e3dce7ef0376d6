"""The client side of `apugw fleet`: find the logs, submit one task each, gather them as they complete,
and write the trend store and the fault history in cycle order per unit, alone.

Cycle order is the order of the log paths, compared with their numbers as numbers (`cycle_9` before
`cycle_10`; logs named by date sort by date): it does not depend on the clock a log was recorded
with (the simulator's cycles all start at t = 0). Results arrive in any order; a result is written
once every log before it in that order has arrived (written, or reported as failed), so each unit's
cycles reach the store in order while the store is filled as the run goes, not all at the end.
Only this process opens the store and the fault history: workers never touch them (SQLite on a shared file system is not
safe for many writers, and one writer needs no lock).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

from gateway.errors import UsageError
from gateway.fleet.task import LogResult, LogTask, replay_log

LOG_SUFFIXES = (".mcap", ".log", ".asc", ".blf", ".trc", ".csv")


def natural_key(path: str) -> list:
    """Sort key: the path's digit runs compared as numbers."""
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", path)]


def find_logs(inputs: Iterable[str]) -> list[Path]:
    """The logs named, and the .mcap files under the folders named (recursively), in cycle order."""
    found: dict[Path, None] = {}
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            for f in p.rglob("*.mcap"):
                if f.is_file():
                    found[f.resolve()] = None
        elif p.is_file():
            if p.suffix.lower() not in LOG_SUFFIXES:
                raise UsageError(f"{p}: not a log file ({', '.join(LOG_SUFFIXES)})")
            found[p.resolve()] = None
        else:
            raise UsageError(f"{p}: no such file or folder")
    if not found:
        raise UsageError(f"no .mcap logs in {' '.join(map(str, inputs))}")
    return sorted(found, key=lambda f: natural_key(str(f)))


def make_tasks(logs: list[Path], unit_from: str) -> list[LogTask]:
    """unit_from "dir": the log's folder name is the unit; "meta": the worker reads the log's metadata."""
    if unit_from not in ("dir", "meta"):
        raise UsageError(f"--unit-from {unit_from!r}: dir or meta")
    return [LogTask(str(p), p.parent.name if unit_from == "dir" else None) for p in logs]


class NoFaultHistory:
    """No fault history written (the writer is gateway.fleet.history.FleetFaultHistory: same call)."""

    def add(self, unit: str, source: str, calls: list) -> bool:
        return False


@dataclass
class FleetRun:
    """Everything the run found, in cycle order."""

    results: list[LogResult] = field(default_factory=list)
    new_records: dict[str, int] = field(default_factory=dict)      # unit -> trend records added

    @property
    def failures(self) -> list[LogResult]:
        return [r for r in self.results if not r.ok]


class OrderedWriter:
    """Writes results in the order of `tasks` as they arrive in any order (see the module docstring)."""

    def __init__(self, tasks: list[LogTask], store, fault_history=None):
        self.index = {t.path: i for i, t in enumerate(tasks)}
        self.pending: dict[int, LogResult] = {}
        self.next = 0
        self.store = store
        self.faults = fault_history or NoFaultHistory()
        self.run = FleetRun()

    def arrived(self, res: LogResult) -> None:
        self.pending[self.index[res.path]] = res
        while self.next in self.pending:
            self._write(self.pending.pop(self.next))
            self.next += 1

    def _write(self, res: LogResult) -> None:
        self.run.results.append(res)
        if not res.ok:
            return
        n = self.store.add(res.unit, res.trend_records, res.source)
        self.run.new_records[res.unit] = self.run.new_records.get(res.unit, 0) + n
        self.faults.add(res.unit, res.source, res.history_calls)


def run_fleet(client, tasks: list[LogTask], store, *, config_path: str | None = None, dbc_path: str | None = None,
              fault_history=None, on_result: Callable[[LogResult], None] | None = None) -> FleetRun:
    """One task per log on `client` (a distributed.Client), gathered with as_completed."""
    from distributed import as_completed
    writer = OrderedWriter(tasks, store, fault_history)
    futures = {client.submit(replay_log, t, config_path, dbc_path, pure=False,
                             key=f"apugw-fleet-{i}-{Path(t.path).name}"): t for i, t in enumerate(tasks)}
    for fut in as_completed(futures):
        res = _result_of(fut, futures[fut])
        fut.release()                      # the worker may forget it: the client has it now
        writer.arrived(res)
        if on_result is not None:
            on_result(res)
    return writer.run


def run_serial(tasks: list[LogTask], store, *, config_path: str | None = None, dbc_path: str | None = None,
               fault_history=None, on_result: Callable[[LogResult], None] | None = None) -> FleetRun:
    """The same run in this process, one log after the other (the reference the cluster run equals)."""
    writer = OrderedWriter(tasks, store, fault_history)
    for t in tasks:
        res = replay_log(t, config_path, dbc_path)
        writer.arrived(res)
        if on_result is not None:
            on_result(res)
    return writer.run


def _result_of(fut, task: LogTask) -> LogResult:
    """The task's LogResult; a task that died (its worker killed, out of memory, lost) as a failure."""
    if fut.status == "finished":
        return fut.result()
    try:
        exc = fut.exception()
    except Exception as err:  # cancelled futures raise here
        exc = err
    return LogResult(path=task.path, unit=task.unit, failure=f"task failed on the cluster: {type(exc).__name__}: {exc}")
