"""Alarm latching with hysteresis, fault events, and the health state.

Latching is kept apart from the posterior: a fault is raised when the classifier's
decision names it for `raise_s` seconds in a row, and cleared only when the healthy
posterior has stayed above `clear_probability` for `clear_s` seconds (hysteresis: the
level that clears is not the level that raises, and both need time). Each raise emits a
FaultEvent(kind="raised") with the catalogue's SPN/FMI and the fault's occurrence count
(J1939 OC, counts raises, 1..126); each clear a FaultEvent(kind="cleared").

Health state, worst first:
    COMM_FAULT    the pipeline said the ECU is silent or frozen (set_comm_ok(False, t))
    SENSOR_FAULT  a sensor fault is latched, or a data-quality problem (a stuck or persistently
                  invalid channel): never reported as an engine fault
    WARNING / CAUTION / ADVISORY   the worst catalogue severity among latched faults
    ADVISORY      nothing latched but the healthy posterior is below `advisory_probability`
    NORMAL
"""

from __future__ import annotations

from dataclasses import dataclass

from gateway.contract import HYPOTHESES
from gateway.faults.catalogue import FaultCatalogue

_RANK = {"NORMAL": 0, "ADVISORY": 1, "CAUTION": 2, "WARNING": 3}


@dataclass(frozen=True)
class FaultEvent:
    t: float
    kind: str            # "raised" | "cleared"
    fault: str
    spn: int
    fmi: int
    occurrence_count: int

    def as_dict(self) -> dict:
        return {"kind": self.kind, "fault": self.fault, "spn": self.spn, "fmi": self.fmi,
                "occurrence_count": self.occurrence_count}


class AlarmLatch:
    """Turns decisions and posteriors into latched alarms, events and a health state."""

    def __init__(self, raise_s: float = 0.2, clear_s: float = 5.0, clear_probability: float = 0.9,
                 advisory_probability: float = 0.5, catalogue: FaultCatalogue | None = None):
        self.raise_s = float(raise_s)
        self.clear_s = float(clear_s)
        self.clear_probability = float(clear_probability)
        self.advisory_probability = float(advisory_probability)
        self.catalogue = catalogue or FaultCatalogue.default()
        self.latched: dict[str, float] = {}          # fault -> time raised
        self.occurrences: dict[str, int] = {}     # occurrence counts (a fault memory may carry them over)
        self.raised_in_run: set[str] = set()       # the faults raised since this latch began (this run)
        self._candidate: str | None = None
        self._candidate_since = 0.0
        self._healthy_since: float | None = None
        self.comm_ok = True
        self.data_quality_ok = True
        self.health_state = "NORMAL"

    def set_comm_ok(self, ok: bool, t: float) -> None:
        self.comm_ok = bool(ok)

    def step(self, t: float, decision: str, posterior, data_quality_ok: bool = True) -> list[FaultEvent]:
        events: list[FaultEvent] = []
        self.data_quality_ok = data_quality_ok
        p_healthy = float(posterior[0])
        # raise: the same fault decided for raise_s
        if decision != "healthy":
            if decision != self._candidate:
                self._candidate, self._candidate_since = decision, t
            if decision not in self.latched and t - self._candidate_since >= self.raise_s - 1e-9:
                self.latched[decision] = t
                oc = min(self.occurrences.get(decision, 0) + 1, 126)
                self.occurrences[decision] = oc
                self.raised_in_run.add(decision)
                e = self.catalogue[decision]
                events.append(FaultEvent(t, "raised", decision, e.spn, e.fmi, oc))
        else:
            self._candidate = None
        # clear: healthy posterior high for clear_s
        if p_healthy >= self.clear_probability:
            if self._healthy_since is None:
                self._healthy_since = t
            if self.latched and t - self._healthy_since >= self.clear_s - 1e-9:
                for fault in list(self.latched):
                    del self.latched[fault]
                    e = self.catalogue[fault]
                    events.append(FaultEvent(t, "cleared", fault, e.spn, e.fmi, self.occurrences[fault]))
        else:
            self._healthy_since = None
        self.health_state = self._health(p_healthy)
        return events

    def _health(self, p_healthy: float) -> str:
        if not self.comm_ok:
            return "COMM_FAULT"
        if "sensor_fault" in self.latched or not self.data_quality_ok:
            return "SENSOR_FAULT"
        worst = "NORMAL"
        for fault in self.latched:
            sev = self.catalogue[fault].severity
            if _RANK.get(sev, 0) > _RANK[worst]:
                worst = sev
        if worst == "NORMAL" and p_healthy < self.advisory_probability:
            worst = "ADVISORY"
        return worst

    @property
    def alarms(self) -> tuple[str, ...]:
        latched = self.latched
        return tuple(h for h in HYPOTHESES if h in latched) if latched else ()
