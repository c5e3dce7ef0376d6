"""Ambient and load corrections of the trended parameters (the `[trend.correction]` table of a type file).

A run record's parameters are already referred to the reference point through the type's schedules
(gateway.trend.monitor); what the schedules miss on a given type shows as a dependence of the healthy
record on the cycle's conditions. That residual dependence is taken out linearly::

    x = [T_in - 288.15 K,  h_p,  L - L_ref,  B - B_ref]            (h_p: ISA pressure altitude, km)
    y_corrected = y - c . x                                          (c = [trend.correction] KEY)

h_p = 44.3308 (1 - (p_amb / 101.325) ** 0.190263) km (ISA troposphere). A start parameter (peak start
EGT, time to 95 %) has no load or bleed: its c[2], c[3] are 0 and not fitted. The coefficients are fitted
on healthy cycles by gateway.trend.calibration; zeros leave the records as the schedules make them.
"""

from __future__ import annotations

import math

T_STD = 288.15
P_STD = 101.325
# the record keys corrected, and which of them are start parameters (no load or bleed term)
CORRECTED = ("egt_margin_k", "oil_pressure_ref_kpa", "vibration_100_mm_s", "fuel_flow_ref_kgh",
             "peak_start_egt_k", "time_to_95_s")
START_PARAMETERS = ("peak_start_egt_k", "time_to_95_s")
REGRESSORS = ("inlet_temp_k", "pressure_altitude_km", "load_kw", "bleed_pct")
REGRESSOR_UNITS = ("K", "km", "kW", "%")


def pressure_altitude_km(p_kpa: float) -> float:
    """ISA pressure altitude of an ambient pressure [km]."""
    return 44.3308 * (1.0 - (p_kpa / P_STD) ** 0.190263)


def regressors(rec: dict, reference_load_kw: float, reference_bleed_pct: float) -> list[float] | None:
    """x of a run record (None when the record has no steady running, hence no ambient)."""
    tin, pamb = rec.get("inlet_temp_k"), rec.get("ambient_pressure_kpa")
    load, bleed = rec.get("load_kw"), rec.get("bleed_pct")
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in (tin, pamb, load, bleed)):
        return None
    return [tin - T_STD, pressure_altitude_km(pamb), load - reference_load_kw, bleed - reference_bleed_pct]


def correct(raw: dict[str, float | None], x: list[float], coefficients: dict[str, list[float]]
            ) -> dict[str, float | None]:
    """y - c . x for every parameter of `raw` that has coefficients (None stays None)."""
    out = {}
    for key, y in raw.items():
        c = coefficients.get(key)
        if y is None or c is None:
            out[key] = y
            continue
        n = 2 if key in START_PARAMETERS else 4
        out[key] = float(y) - sum(float(c[j]) * x[j] for j in range(n))
    return out
