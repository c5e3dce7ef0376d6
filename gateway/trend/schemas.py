"""JSON Schemas (draft 2020-12) of /apu/trend and /apu/forecast."""

from __future__ import annotations

from typing import Any

from gateway.estimation.model import HEALTH_NAMES

_NUM = {"type": ["number", "null"]}


def _num(desc: str) -> dict[str, Any]:
    return {"type": ["number", "null"], "description": desc}


def trend() -> dict[str, Any]:
    """/apu/trend: one record at the end of each start (kind "start") and of each run (kind "run")."""
    health_item = {"type": "object", "properties": {"value": _NUM, "std": _NUM, "scatter": _NUM},
                   "required": ["value", "std"]}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "apugw.TrendRecord",
        "description": "Per-cycle trend record (start: start parameters; run: run parameters corrected to the "
                       "reference point on a standard day, and the health-parameter estimates).",
        "type": "object",
        "properties": {
            "t": {"type": "number", "description": "s, time of the record (end of the start or of the run)"},
            "kind": {"enum": ["start", "run"]},
            "t_start": _num("s, start command (null: the log began after the start)"),
            "peak_start_egt_k": _num("K, highest estimated EGT during the start"),
            "time_to_95_s": _num("s, start command to 95 % speed"),
            "start_complete": {"type": ["boolean", "null"]},
            "inlet_temp_k": _num("K, mean inlet temperature"),
            "ambient_pressure_kpa": _num("kPa, mean ambient pressure"),
            "theta": _num("inlet temperature / 288.15 K"),
            "pressure_altitude_km": _num("km, ISA pressure altitude of the mean ambient pressure"),
            "load_kw": _num("kW, mean generator load over steady running"),
            "bleed_pct": _num("%, mean bleed demand over steady running"),
            "uncorrected": {"type": "object", "description": "the corrected parameters as the schedules alone "
                            "give them, before the type's ambient and load corrections ([trend.correction])",
                            "additionalProperties": _NUM},
            "steady_s": _num("s of steady running the run parameters are averaged over"),
            "egt_ref_k": _num("K, EGT at the reference point, standard day"),
            "egt_margin_k": _num("K, EGT running limit minus egt_ref_k"),
            "oil_pressure_ref_kpa": _num("kPa, oil pressure at 100 % speed"),
            "vibration_100_mm_s": _num("mm/s, vibration at 100 % speed"),
            "fuel_flow_ref_kgh": _num("kg/h, corrected fuel flow W/(delta sqrt(theta)) at the reference load"),
            "health": {"type": "object", "description": "health-parameter estimates over steady running",
                       "properties": {n: health_item for n in HEALTH_NAMES}},
            "alarms": {"type": "array", "items": {"type": "string"}},
            "end": {"enum": ["start_complete", "shutdown", "finish"]},
        },
        "required": ["t", "kind"],
    }


def forecast() -> dict[str, Any]:
    """/apu/forecast: an active fault's magnitude, growth rate and time to its limit (at most 1 Hz)."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "apugw.FaultForecast",
        "description": "In-run forecast of an active fault: the affected health parameter's magnitude above its "
                       "pre-fault level, its growth rate (least squares over a window), and the time until the "
                       "parameter reaches its configured limit with an interval.",
        "type": "object",
        "properties": {
            "t": {"type": "number", "description": "s"},
            "fault": {"type": "string"},
            "parameter": {"type": "string", "description": "health parameter (gateway.estimation.model)"},
            "value": _num("current estimate of the parameter"),
            "magnitude": _num("parameter minus its pre-fault level"),
            "magnitude_std": _num("EKF standard deviation of the estimate"),
            "growth_rate_per_s": _num("d parameter / dt"),
            "growth_rate_std": _num("standard error of the growth rate"),
            "limit": _num("parameter value at the configured limit"),
            "time_to_limit_s": _num("s, null when not growing toward the limit"),
            "time_to_limit_lo_s": _num("s, early end of the interval"),
            "time_to_limit_hi_s": _num("s, late end of the interval (null: unbounded)"),
            "level": {"type": "number", "description": "two-sided level of the interval"},
            "status": {"enum": ["growing", "steady", "at_limit", "settling"]},
        },
        "required": ["t", "fault", "parameter", "status"],
    }
