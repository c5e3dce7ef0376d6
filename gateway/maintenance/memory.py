"""The fault memory: active and previously active codes with their counts, and the cycle's faults.

Functional core (no I/O): fed with the diagnosis' FaultEvents (`raised`, `cleared`) and the state
of each step; asked for the DM1 (active) and DM2 (previously active) codes.

Rules (SAE J1939-73):
- a raised code is active (DM1); its occurrence count (OC) counts its raises, 1..126, and carries
  on across cycles and restarts (the history gives it back);
- a code that clears, or that is still active when the APU's operating cycle ends (the ECU fell
  silent: the fault is no longer observable, which is not the same as healthy), becomes previously
  active (DM2), with its count, until DM3 clears the previously active codes;
- DM11 erases the active codes (their counts and freeze frames too): a fault still there is raised
  again by the diagnosis, with OC 1;
- the first raise of a code keeps its freeze frame (DM4) until the code is erased.

Per cycle, every fault that was active in it: first raise and last time active, the phase (APU
mode) at the first raise and every phase it was active in, the peak magnitude (largest |signature|
component, in the signature's scale units: how far the health parameters were from the unit's
reference) and the peak posterior probability, how it ended.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field


@dataclass
class Code:
    """One DTC in the memory."""

    fault: str
    spn: int
    fmi: int
    count: int
    active: bool = False


@dataclass
class CycleFault:
    """A fault active during the cycle."""

    fault: str
    ata: str
    spn: int
    fmi: int
    first_t: float
    last_t: float
    phase: str | None
    phases: list = field(default_factory=list)
    peak_magnitude: float | None = None
    peak_probability: float = 0.0
    occurrence_count: int = 1
    raises: int = 1
    end: str = "active"          # active | cleared | cleared_by_dm11 | active_at_cycle_end

    def as_dict(self) -> dict:
        return asdict(self)


class FaultMemory:
    def __init__(self, catalogue):
        self.catalogue = catalogue
        self._names = tuple(e.name for e in catalogue)     # the posterior's order (HYPOTHESES)
        self.codes: dict[str, Code] = {}
        self.freeze: dict[str, object] = {}          # fault -> FreezeFrame of its first raise
        self.cycle: dict[str, CycleFault] = {}
        self.cycle_start: float | None = None
        self.last_t: float | None = None

    # -- loading (a restart) ----------------------------------------------------------------
    def load(self, codes: list[Code], freeze: dict) -> None:
        """Codes from the history: all previously active (nothing is active before it is raised again)."""
        for c in codes:
            self.codes[c.fault] = Code(c.fault, c.spn, c.fmi, c.count, False)
        self.freeze.update(freeze)

    def counts(self) -> dict[str, int]:
        return {f: c.count for f, c in self.codes.items()}

    # -- the diagnosis ----------------------------------------------------------------------
    def on_step(self, t: float, mode: str | None, step) -> list:
        """Take one step's events and state; returns the events that were first raises (need a freeze frame)."""
        if self.cycle_start is None:
            self.cycle_start = t
        self.last_t = t
        firsts = []
        for ev in step.events:
            if ev.kind == "raised":
                if self._raised(ev, mode):
                    firsts.append(ev)
            elif ev.kind == "cleared":
                self._cleared(ev)
        if self.cycle:
            self._track(t, mode, step)
        return firsts

    def _raised(self, ev, mode) -> bool:
        code = self.codes.get(ev.fault)
        first = code is None
        self.codes[ev.fault] = Code(ev.fault, int(ev.spn), int(ev.fmi), int(ev.occurrence_count), True)
        cf = self.cycle.get(ev.fault)
        if cf is None:
            self.cycle[ev.fault] = CycleFault(ev.fault, self.catalogue[ev.fault].ata, int(ev.spn), int(ev.fmi),
                                              ev.t, ev.t, mode, [mode] if mode else [],
                                              occurrence_count=int(ev.occurrence_count))
        else:
            cf.raises += 1
            cf.occurrence_count = int(ev.occurrence_count)
            cf.end = "active"
        return first or ev.fault not in self.freeze

    def _cleared(self, ev) -> None:
        code = self.codes.get(ev.fault)
        if code is not None:
            code.active = False
        cf = self.cycle.get(ev.fault)
        if cf is not None:
            cf.last_t, cf.end = ev.t, "cleared"

    def _track(self, t: float, mode, step) -> None:
        sig = getattr(step, "signature", None)
        magnitude = None
        if sig is not None:
            vals = [abs(float(v)) for v in (sig.tolist() if hasattr(sig, "tolist") else sig)]
            vals = [v for v in vals if math.isfinite(v)]
            magnitude = max(vals) if vals else None
        post = dict(zip(self._names, getattr(step, "posterior_list", None) or []))
        for f, cf in self.cycle.items():
            if cf.end != "active":
                continue
            cf.last_t = t
            if mode and mode not in cf.phases:
                cf.phases.append(mode)
            if magnitude is not None and (cf.peak_magnitude is None or magnitude > cf.peak_magnitude):
                cf.peak_magnitude = magnitude
            p = post.get(f)
            if p is not None and p > cf.peak_probability:
                cf.peak_probability = float(p)

    # -- clearing ----------------------------------------------------------------------------
    def clear_previous(self) -> list[str]:
        """DM3: erase the previously active codes (count and freeze frame); returns their names."""
        gone = [f for f, c in self.codes.items() if not c.active]
        for f in gone:
            del self.codes[f]
            self.freeze.pop(f, None)
        return gone

    def clear_active(self, t: float) -> list[str]:
        """DM11: erase the active codes (count and freeze frame); returns their names."""
        gone = [f for f, c in self.codes.items() if c.active]
        for f in gone:
            del self.codes[f]
            self.freeze.pop(f, None)
            cf = self.cycle.get(f)
            if cf is not None and cf.end == "active":
                cf.last_t, cf.end = t, "cleared_by_dm11"
        return gone

    def end_cycle(self, t: float) -> dict:
        """The cycle is over: its still-active codes become previously active; returns the cycle's summary."""
        for c in self.codes.values():
            c.active = False
        for cf in self.cycle.values():
            if cf.end == "active":
                cf.end = "active_at_cycle_end"
        summary = {"start_t": self.cycle_start, "end_t": t,
                   "faults": [cf.as_dict() for cf in sorted(self.cycle.values(), key=lambda c: c.first_t)],
                   "previously_active": [asdict(c) for c in self.previously_active()]}
        self.cycle = {}
        self.cycle_start = None
        return summary

    # -- what the bus asks for ---------------------------------------------------------------
    def active(self) -> list[Code]:
        return [c for c in self._ordered() if c.active]

    def previously_active(self) -> list[Code]:
        return [c for c in self._ordered() if not c.active]

    def _ordered(self) -> list[Code]:
        order = {n: i for i, n in enumerate(self._names)}
        return sorted(self.codes.values(), key=lambda c: order.get(c.fault, 99))

    def lamps(self) -> set[str]:
        """The lamps the active codes light (each code's lamp in the catalogue)."""
        return {self.catalogue[c.fault].lamp for c in self.active() if self.catalogue[c.fault].lamp}
