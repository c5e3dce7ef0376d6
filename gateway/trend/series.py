"""The trended parameters of a run record, their limits, and the cycles-to-limit forecast of each.

    PARAMETERS[key] -> TrendedParameter(key, label, unit, direction, limit(config))
    forecast_unit(config, run_records) -> {key: CyclesToLimit}
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

from gateway.trend.forecast import CyclesToLimit, cycles_to_limit


@dataclass(frozen=True)
class TrendedParameter:
    key: str
    label: str
    unit: str
    direction: str                     # "min": falls toward a lower limit; "max": rises to an upper one
    limit_of: Callable[[dict], float]

    def limit(self, config: dict) -> float:
        return float(self.limit_of(config["trend"]["limits"]))


PARAMETERS: dict[str, TrendedParameter] = {p.key: p for p in (
    TrendedParameter("egt_margin_k", "EGT margin at reference load, standard day", "K", "min", lambda l: 0.0),
    TrendedParameter("oil_pressure_ref_kpa", "Oil pressure at 100 % speed", "kPa", "min",
                     lambda l: l["oil_pressure_min_kpa"]),
    TrendedParameter("vibration_100_mm_s", "Vibration at 100 % speed", "mm/s", "max",
                     lambda l: l["vibration_max_mm_s"]),
    TrendedParameter("peak_start_egt_k", "Peak start EGT", "K", "max", lambda l: l["egt_start_limit_k"]),
    TrendedParameter("time_to_95_s", "Time to 95 % speed", "s", "max", lambda l: l["start_time_limit_s"]),
)}
# trended, reported, no limit
EXTRA_COLUMNS = (("fuel_flow_ref_kgh", "kg/h"), ("theta", ""))


def forecast_parameter(config: dict, key: str, cycles, values) -> CyclesToLimit:
    fc = config["trend"]["forecast"]
    p = PARAMETERS[key]
    return cycles_to_limit(key, cycles, values, p.limit(config), p.direction,
                           horizon=float(fc["horizon_cycles"]), level=float(fc["interval_level"]),
                           significance=float(fc["slope_significance"]), model=str(fc["model"]),
                           forgetting=float(fc["forgetting"]), min_records=int(fc["min_records"]))


def values_of(records: list[dict], key: str) -> list[float]:
    out = []
    for r in records:
        v = r.get(key)
        out.append(float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                   else math.nan)
    return out


def forecast_unit(config: dict, records: list[dict]) -> dict[str, CyclesToLimit]:
    """Forecast of every trended parameter over the unit's run records (cycle = position in the list)."""
    cycles = list(range(len(records)))
    return {k: forecast_parameter(config, k, cycles, values_of(records, k)) for k in PARAMETERS}
