"""The fleet's fault history: what a worker's maintenance node would write, written by the client.

    recorder = HistoryRecorder()                   # worker: Pipeline(..., history=recorder)
    result.history_calls = recorder.calls          # plain values, pickled back with the LogResult
    with FleetFaultHistory("logs/faults.sqlite") as fh:          # client: the file's one writer
        fh.add("SN42", source, result.history_calls)             # in cycle order per unit

A worker replays its log as a unit with an empty fault memory (it cannot know the unit's earlier cycles:
they may be replayed at the same moment on another worker). The fault history of issue 17 changes only
counting in a replay, never a decision: the fleet's replay is listen-only, so no clear request is
obeyed and no code is erased; the diagnosis does not read the memory. So the client can put a log's
writes on top of the unit's history as `apugw replay --unit` would have written them::

    cycle            = c0 + cycle_in_log          c0: the unit's newest cycle in the history (0: none)
    occurrence count = n0(fault) + count_in_log   n0: the fault's count in the history before the log
    previously active (the cycle summary's DM2 list) = every code of the unit as the history now
                       holds it, in the catalogue's order (as the node's memory lists them)

and a freeze frame only where the history has none for the fault (the node keeps the first raise's).
A log whose source key is in the unit's history already is not written again (a fleet run over the
same folder the next day adds only the new logs).
"""

from __future__ import annotations

import copy
from dataclasses import asdict
from pathlib import Path

from gateway.maintenance.history import FaultHistory
from gateway.maintenance.memory import Code


class HistoryRecorder:
    """Stands in for a FaultHistory in a worker: an empty memory, the node's writes kept as plain values."""

    def __init__(self):
        self.calls: list[tuple[str, dict]] = []

    def memory(self) -> tuple[list, dict]:
        return [], {}

    def next_cycle(self) -> int:
        return 1

    def event(self, t, cycle, kind, record, code=None, phase=None, source_address=None, freeze=None,
              erase=()) -> None:
        self.calls.append(("event", copy.deepcopy({
            "t": t, "cycle": cycle, "kind": kind, "record": record, "code": None if code is None else asdict(code),
            "phase": phase, "source_address": source_address, "freeze": freeze, "erase": list(erase)})))

    def end_cycle(self, cycle, summary) -> None:
        self.calls.append(("end_cycle", copy.deepcopy({"cycle": cycle, "summary": summary})))


def _count(d: dict | None, base: dict[str, int], key: str = "occurrence_count") -> dict | None:
    """d with its occurrence count put on top of the history's count of its fault."""
    if d is None or d.get(key) is None:
        return d
    return dict(d, **{key: int(d[key]) + base.get(d.get("fault"), 0)})


class FleetFaultHistory:
    """The fleet client's writer of one fault history file, for any number of units."""

    def __init__(self, path: str | Path, order: tuple[str, ...] = ()):
        """order: the fault catalogue's names in order (the node's DM2 order); others after them."""
        self.path, self.order = Path(path), {n: i for i, n in enumerate(order)}
        self.history: FaultHistory | None = None

    def _unit(self, unit: str) -> FaultHistory:
        if self.history is None:
            self.history = FaultHistory(self.path, unit)
        else:
            self.history.use_unit(unit)
        return self.history

    def add(self, unit: str, source: str, calls: list[tuple[str, dict]]) -> bool:
        """Write one log's calls on top of the unit's history; False if the log was written before."""
        h = self._unit(unit)
        if h.has_source(source):
            return False
        base = {c.fault: c.count for c in h.memory()[0]}
        c0 = h.next_cycle() - 1
        first = None
        for kind, call in calls:
            first = c0 + call["cycle"] if first is None else first
            if kind == "event":
                self._event(h, call, base, c0)
            else:
                h.end_cycle(c0 + call["cycle"], self._summary(h, call["summary"], base, c0))
        h.add_source(source, first if first is not None else c0 + 1)
        return True

    @staticmethod
    def _event(h: FaultHistory, call: dict, base: dict, c0: int) -> None:
        code = call["code"]
        if code is not None:
            code = Code(**dict(code, count=int(code["count"]) + base.get(code["fault"], 0)))
        freeze = call["freeze"]
        if freeze is not None:
            freeze = dict(_count(freeze, base), cycle=c0 + int(freeze["cycle"]))
        h.event(call["t"], c0 + call["cycle"], call["kind"], _count(call["record"], base), code=code,
                phase=call["phase"], source_address=call["source_address"], freeze=freeze, erase=call["erase"])

    def _summary(self, h: FaultHistory, summary: dict, base: dict, c0: int) -> dict:
        codes = sorted(h.memory()[0], key=lambda c: self.order.get(c.fault, len(self.order)))
        return dict(summary, cycle=c0 + int(summary["cycle"]),
                    faults=[_count(f, base) for f in summary["faults"]],
                    previously_active=[asdict(Code(c.fault, c.spn, c.fmi, c.count, False)) for c in codes])

    # -- what the fleet table shows -----------------------------------------------------------
    def faults_of(self, unit: str) -> tuple[list[str], list[str]]:
        """(active, previously active): the faults still active when the unit's newest cycle ended,
        and the unit's other codes in the history (its DM2 list)."""
        h = self._unit(unit)
        cycles = h.cycles()
        last = cycles[-1]["faults"] if cycles else []
        active = sorted(f["fault"] for f in last if f.get("end") in ("active", "active_at_cycle_end"))
        previous = sorted(c.fault for c in h.memory()[0] if c.fault not in active)
        return active, previous

    def close(self) -> None:
        if self.history is not None:
            self.history.close()
            self.history = None

    def __enter__(self) -> "FleetFaultHistory":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
