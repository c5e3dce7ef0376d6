"""The trended parameters of a run record, their limits, and the cycles-to-limit forecast of each.

    PARAMETERS[key] -> TrendedParameter(key, label, unit, direction, limit(config))
    values_of(run_records, key) -> the unit's series of that parameter
    forecast_unit(config, run_records) -> {key: CyclesToLimit}

The EGT margin of a unit's series has the offset's growth referred to the reference fuel flow. A
record's margin adds the EKF's EGT offset dT_i, measured at the cycle's own fuel flow W_i, to the
schedule at the reference W_ref. A turbine that extracts less work leaves a fraction of the fuel's
heat in the exhaust: what it adds to the EGT grows with the fuel burnt, k W. A unit's own offset when
healthy (what the type's schedule misses on it) does not. So over the unit's records::

    u       = median(dT_1 .. dT_m)                 the unit's own level: its first m = BASELINE_RECORDS
                                                    records with an offset (no later record moves it)
    margin_i' = margin_i - (dT_i - u) (W_ref,i / W_i - 1)

i.e. the offset's growth since the unit's first records scaled from W_i to W_ref (a short cycle's
steady running is mostly below the reference load: unscaled, the margin of a worn unit read ~20 %
too healthy on apu36); the record itself keeps the margin as measured (the calibration's and the
correction's quantity). Records without the fuel flows (older stores) are left as they are.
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


BASELINE_RECORDS = 3


def _number(v) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else math.nan


def values_of(records: list[dict], key: str) -> list[float]:
    """The unit's series of `key` over its run records (nan where a record has none); the EGT margin
    with the offset's growth referred to the reference fuel flow (module docstring)."""
    out = [_number(r.get(key)) for r in records]
    if key == "egt_margin_k":
        out = margin_at_reference_fuel(records, out)
    return out


def _scaling_inputs(rec: dict) -> tuple[float, float, float]:
    """(dT, W, W_ref) of a run record (nan where missing)."""
    h = rec.get("health") or {}
    off = _number((h.get("egt_offset") or {}).get("value"))
    w_ref = _number((rec.get("uncorrected") or {}).get("fuel_flow_ref_kgh", rec.get("fuel_flow_ref_kgh")))
    return off, _number(rec.get("fuel_flow_kgh")), w_ref


def margin_at_reference_fuel(records: list[dict], margins: list[float]) -> list[float]:
    """margin_i - (dT_i - u) (W_ref,i / W_i - 1), u the median offset of the first BASELINE_RECORDS."""
    inputs = [_scaling_inputs(r) for r in records]
    first = [off for off, w, w_ref in inputs if math.isfinite(off)][:BASELINE_RECORDS]
    if not first:
        return margins
    first.sort()
    u = first[len(first) // 2] if len(first) % 2 else 0.5 * (first[len(first) // 2 - 1] + first[len(first) // 2])
    out = []
    for m, (off, w, w_ref) in zip(margins, inputs):
        ok = math.isfinite(m) and math.isfinite(off) and math.isfinite(w_ref) and w > 0.0
        out.append(m - (off - u) * (w_ref / w - 1.0) if ok else m)
    return out


def forecast_unit(config: dict, records: list[dict]) -> dict[str, CyclesToLimit]:
    """Forecast of every trended parameter over the unit's run records (cycle = position in the list)."""
    cycles = list(range(len(records)))
    return {k: forecast_parameter(config, k, cycles, values_of(records, k)) for k in PARAMETERS}
