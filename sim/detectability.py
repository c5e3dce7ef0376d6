"""The detectability table: per fault type and onset phase, the smallest magnitude detected in most cycles.

For each fault type and onset phase (hung_start: the start only) and each unit history length h (a new
unit, h = 0, and a unit with h healthy cycles of history), the fault is injected at a ladder of
magnitudes, `levels` times the low end of its incipient range (sim.faults.MAGNITUDE_RANGES), in `cycles`
cycles each (cycle k on unit k, so every level and history sees the same units). A cycle detects the
fault when the method's score reaches beta at or after the onset (the evaluation's rule); it names it
when the fault named then is the injected one. The table gives, per cell, the detection and naming
rate at each level and the smallest level whose detection rate is at least `rate`, beside the
incipient range and the false-alarm rate of the same configuration (from the evaluation).

Units' histories are their first h healthy cycles (those in which no fault was raised), run once each.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gateway.contract import FAULTS
from sim.experiment import CycleSpec, Protocol, draw_history
from sim.faults import MAGNITUDE_RANGES, ONSET_PHASES


@dataclass
class DetectProtocol:
    base: Protocol = field(default_factory=Protocol)
    levels: tuple = (0.5, 1.0, 2.0)          # multiples of the incipient range's low end
    cycles: int = 20                          # per cell and level (one unit each)
    histories: tuple = (0, 10)                # healthy history cycles per unit
    faults: tuple = FAULTS
    phases: tuple = ONSET_PHASES
    rate: float = 0.95

    def units_protocol(self) -> Protocol:
        from dataclasses import replace
        return replace(self.base, units=self.cycles, history=max(self.histories))


def cells(dp: DetectProtocol) -> list[tuple[str, str]]:
    return [(f, ph) for f in dp.faults for ph in (("start",) if f == "hung_start" else dp.phases)]


def history_jobs(dp: DetectProtocol) -> list[CycleSpec]:
    """Every unit's healthy history cycles (the evaluation's seeds for them)."""
    return draw_history(dp.units_protocol()) if max(dp.histories) > 0 else []


def cycle_jobs(dp: DetectProtocol) -> list[tuple[tuple, CycleSpec, int]]:
    """((fault, phase, level, h), spec, h) for every cycle of the table; seeds from the cell and unit."""
    out = []
    seed0 = dp.base.seed
    for ci, (f, ph) in enumerate(cells(dp)):
        lo = MAGNITUDE_RANGES[f][0]
        for level in dp.levels:
            for k in range(dp.cycles):
                seed = int(np.random.SeedSequence([seed0, 0xDE7, ci, k]).generate_state(1)[0])
                for h in dp.histories:
                    spec = CycleSpec(-1, seed, f, k, ph, magnitude=round(level * lo, 6))
                    out.append(((f, ph, level, h), spec, h))
    return out


def table(dp: DetectProtocol, outcomes: dict[tuple, list[dict]]) -> list[dict]:
    """Rows per (fault, phase, h): rates at each level and the smallest level detected at dp.rate.
    outcomes[(fault, phase, level, h)]: the method's CycleOutcome dicts of that cell and level."""
    rows = []
    for f, ph in cells(dp):
        lo, hi = MAGNITUDE_RANGES[f]
        for h in dp.histories:
            per = []
            for level in dp.levels:
                got = outcomes.get((f, ph, level, h), [])
                n = len(got)
                det = sum(1 for o in got if o["detected_t"] is not None)
                named = sum(1 for o in got if o["detected_t"] is not None and o["isolated"] == f)
                per.append({"level": level, "magnitude": level * lo, "cycles": n,
                            "detected": det / n if n else float("nan"), "named": named / n if n else float("nan")})
            ok = [p["magnitude"] for p in per if p["cycles"] and p["detected"] >= dp.rate]
            rows.append({"fault": f, "phase": ph, "history": h, "incipient_range": [lo, hi],
                         "smallest_detected": min(ok) if ok else None, "levels": per})
    return rows


def render(rows: list[dict], rate: float, false_alarms_per_hour: float | None = None) -> list[str]:
    """A markdown table: per fault, phase and history the smallest magnitude detected at `rate`."""
    fa = "" if false_alarms_per_hour is None else f" at {false_alarms_per_hour:.2f} false alarms per hour"
    lines = [f"Smallest magnitude detected in >= {rate:.0%} of cycles{fa} (detected / named right per level):", "",
             "| fault | onset phase | history | incipient range | smallest detected | per level |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lv = ", ".join(f"{p['magnitude']:g}: {p['detected']:.0%}/{p['named']:.0%}" for p in r["levels"])
        sm = "none of the levels" if r["smallest_detected"] is None else f"{r['smallest_detected']:g}"
        lines.append(f"| {r['fault']} | {r['phase']} | {r['history']} | {r['incipient_range'][0]:g}-"
                     f"{r['incipient_range'][1]:g} | {sm} | {lv} |")
    return lines
