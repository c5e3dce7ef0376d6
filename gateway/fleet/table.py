"""The fleet table: per unit, its cycles, faults, worst margin to a limit and the forecast to it.

    rows = fleet_table(config, results, runs_by_unit)     # functional core: data in, rows out
    text = render_table(rows)

For each trended parameter with a limit (gateway.trend.series.PARAMETERS) the newest cycle's margin is
taken as a fraction of the limit, so parameters in K, kPa, mm/s and s compare::

    margin = (value - limit) / |limit|        (a lower limit: oil pressure)
    margin = (limit - value) / |limit|        (an upper limit: vibration, start EGT, time to 95 %)
    EGT margin (its limit is 0 K): margin_K / egt_running_limit_k, the fraction the corrected EGT
    is below its running limit

and the cycles to limit come from the unit's whole trend history in the store (forecast_unit). The
unit's worst parameter is the one with the fewest forecast cycles to its limit, else the smallest
margin; units are sorted worst first by the same key (at or past a limit first, then forecast cycles,
then margin). Active and previously active faults: given per unit from the fault history (active at
the end of the unit's newest cycle there, and its other codes); without it, latched at the end of the
unit's newest cycle in this run, and raised in one of its cycles of this run and no longer active.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from gateway.trend.series import PARAMETERS, forecast_unit


@dataclass
class UnitRow:
    unit: str
    logs: int                             # this run's logs of the unit that could be used
    failed: int                           # ... and that could not
    cycles: int                           # run records in the store (the unit's whole history)
    active_faults: list = field(default_factory=list)
    previous_faults: list = field(default_factory=list)
    worst_parameter: str | None = None
    value: float | None = None
    limit: float | None = None
    margin_fraction: float | None = None
    cycles_to_limit: float | None = None  # forecast median (None: no forecast)
    forecast_status: str | None = None
    forecast_text: str = "-"

    def sort_key(self) -> tuple:
        ctl = self.cycles_to_limit if self.cycles_to_limit is not None else math.inf
        m = self.margin_fraction if self.margin_fraction is not None else math.inf
        return (ctl, m, self.unit)

    def as_dict(self) -> dict:
        return asdict(self)


def margin_fraction(key: str, value: float, config: dict) -> float:
    p = PARAMETERS[key]
    if key == "egt_margin_k":
        return value / abs(float(config["trend"]["limits"]["egt_running_limit_k"]))
    lim = p.limit(config)
    gap = (value - lim) if p.direction == "min" else (lim - value)
    return gap / abs(lim) if lim else gap


def _latest(runs: list[dict], key: str) -> float | None:
    for r in reversed(runs):
        v = r.get(key)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            return float(v)
    return None


def _worst(config: dict, runs: list[dict]) -> dict | None:
    """The parameter nearest its limit: fewest forecast cycles, else smallest margin."""
    forecasts = forecast_unit(config, runs) if runs else {}
    best = None
    for key, p in PARAMETERS.items():
        v = _latest(runs, key)
        if v is None:
            continue
        fc = forecasts.get(key)
        ctl = fc.median if fc is not None and fc.status in ("forecast", "at_limit") else None
        cand = {"worst_parameter": key, "value": v, "limit": p.limit(config),
                "margin_fraction": margin_fraction(key, v, config), "cycles_to_limit": ctl,
                "forecast_status": fc.status if fc is not None else None,
                "forecast_text": fc.text() if fc is not None else "-"}
        k = (ctl if ctl is not None else math.inf, cand["margin_fraction"])
        if best is None or k < best[0]:
            best = (k, cand)
    return None if best is None else best[1]


def fleet_table(config: dict, results: list, runs_by_unit: dict[str, list[dict]],
                faults_by_unit: dict[str, tuple[list, list]] | None = None) -> list[UnitRow]:
    """Rows of the units in `results` (LogResults in cycle order), worst first; faults_by_unit:
    (active, previously active) per unit from the fault history."""
    rows: dict[str, UnitRow] = {}
    raised: dict[str, set] = {}
    for r in results:
        if r.unit is None:
            continue
        row = rows.setdefault(r.unit, UnitRow(r.unit, 0, 0, 0))
        if not r.ok:
            row.failed += 1
            continue
        row.logs += 1
        row.active_faults = list(r.active_faults)           # the newest cycle's, in cycle order
        raised.setdefault(r.unit, set()).update(e["fault"] for e in r.fault_events if e.get("kind") == "raised")
    for unit, row in rows.items():
        runs = runs_by_unit.get(unit, [])
        row.cycles = len(runs)
        if faults_by_unit is not None and unit in faults_by_unit:
            row.active_faults, row.previous_faults = (list(x) for x in faults_by_unit[unit])
        else:
            row.previous_faults = sorted(raised.get(unit, set()) - set(row.active_faults))
        w = _worst(config, runs)
        if w is not None:
            for k, v in w.items():
                setattr(row, k, v)
    return sorted(rows.values(), key=UnitRow.sort_key)


def _fmt_margin(row: UnitRow) -> str:
    if row.margin_fraction is None:
        return "-"
    p = PARAMETERS[row.worst_parameter]
    return f"{row.worst_parameter} {row.value:.4g} {p.unit} ({100 * row.margin_fraction:+.1f} %)"


def render_table(rows: list[UnitRow]) -> str:
    head = ["unit", "cycles", "logs", "failed", "active faults", "previously active", "worst margin to a limit",
            "cycles to limit"]
    body = [[r.unit, str(r.cycles), str(r.logs), str(r.failed), ",".join(r.active_faults) or "-",
             ",".join(r.previous_faults) or "-", _fmt_margin(r), r.forecast_text] for r in rows]
    widths = [max(len(h), *(len(b[j]) for b in body)) if body else len(h) for j, h in enumerate(head)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths)).rstrip()]
    lines += ["  ".join(v.ljust(w) for v, w in zip(b, widths)).rstrip() for b in body]
    return "\n".join(lines)
