"""What `apugw trend show` prints, as data: the unit's cycles and the forecast of every trended
parameter, built once (trend_view) and either dumped as JSON or formatted as the table (table_lines),
so that the two carry the same numbers.

    view = trend_view("SN1", store.keyed_records("SN1"), config, store_path)
    json.dumps(view)            # --json
    "\\n".join(table_lines(view))

A forecast record (forecast_record): parameter, label, unit, direction, limit, status, the newest
record's value ("latest") and the fitted trend's value at the newest cycle ("value"), "cycles_left"
(median cycles from the newest cycle to the limit), "interval" [early, late] (late null: beyond the
horizon) at "level", slope per cycle and its t, the number of records, the method (trend model,
forgetting, significance, horizon), and the text the table prints.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

from gateway.errors import UsageError
from gateway.trend.cycles import CycleKey
from gateway.trend.forecast import CyclesToLimit
from gateway.trend.series import PARAMETERS, forecast_unit

# The limits a type file must hold for the forecast (trend.limits keys).
LIMIT_KEYS = ("egt_running_limit_k", "egt_start_limit_k", "start_time_limit_s", "oil_pressure_min_kpa",
              "vibration_max_mm_s")
_TYPE_TREND_KEYS = ("fuel_drag_kgh", "fuel_bleed_kgh", "fuel_const_kgh", "fuel_per_kw", "correction")


def check_type_limits(config_path) -> None:
    """A type file (one with [model], or the trend's schedules or corrections) must hold every limit of
    LIMIT_KEYS in [trend.limits]: limits are per APU type, and the shipped defaults are another type's.
    UsageError naming the file and the first missing limit; a file that is not a type file passes."""
    if config_path is None:
        return
    p = Path(config_path)
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise UsageError(f"{p}: cannot read the configuration: {exc}") from None
    trend = data.get("trend", {}) if isinstance(data.get("trend"), dict) else {}
    if "model" not in data and not any(k in trend for k in _TYPE_TREND_KEYS):
        return
    limits = trend.get("limits", {}) if isinstance(trend.get("limits"), dict) else {}
    missing = [k for k in LIMIT_KEYS if k not in limits]
    if missing:
        raise UsageError(f"{p}: this APU type file has no trend.limits.{missing[0]} (missing: "
                         f"{', '.join(missing)}); limits are per type: add a [trend.limits] table with the "
                         f"type's own values from its maintenance manual (the defaults are another type's)")


def _num(v):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def forecast_text(rec: dict) -> str:
    """The table's words for a forecast record (the same as CyclesToLimit.text())."""
    if rec["status"] == "forecast":
        lo, hi = rec["interval"]
        hi_s = f"{hi:.0f}" if hi is not None else f">{rec['method']['horizon_cycles']:.0f}"
        return f"{rec['cycles_left']:.0f} cycles ({lo:.0f}-{hi_s}, {rec['level']:.0%})"
    return {"no_trend": "no significant trend", "beyond_horizon": "beyond the horizon",
            "at_limit": "at or past the limit", "too_few": "too few records"}[rec["status"]]


def forecast_record(c: CyclesToLimit, config: dict, latest: float | None) -> dict:
    p = PARAMETERS[c.parameter]
    fc = config["trend"]["forecast"]
    value = _num(float(c.fit.mean(c.fit.k_last))) if c.fit is not None else None
    rec = {"parameter": c.parameter, "label": p.label, "unit": p.unit, "direction": c.direction,
           "limit": c.limit, "status": c.status, "latest": latest, "value": value,
           "cycles_left": _num(c.median), "interval": [_num(c.lo), _num(c.hi)], "level": c.level,
           "slope_per_cycle": _num(c.slope_per_cycle), "slope_t": _num(c.slope_t), "n": c.n,
           "method": {"model": str(fc["model"]), "fit": "weighted least squares, Student-t prediction interval",
                      "forgetting": float(fc["forgetting"]), "significance": float(fc["slope_significance"]),
                      "horizon_cycles": float(fc["horizon_cycles"]), "min_records": int(fc["min_records"])}}
    rec["text"] = forecast_text(rec)
    return rec


def trend_view(unit: str, keyed: list[tuple[dict, str, CycleKey | None]], config: dict, store: str = "") -> dict:
    """The unit's cycles (cycle number = position in cycle order) and every parameter's forecast."""
    runs = [r for r, _, _ in keyed]
    cycles = [{"cycle": i, "key": None if k is None else k.value, "key_basis": None if k is None else k.basis,
               "source": src, "record": r} for i, (r, src, k) in enumerate(keyed)]
    fcs = forecast_unit(config, runs)
    forecasts = {}
    for key, c in fcs.items():
        latest = next((_num(r.get(key)) for r in reversed(runs) if _num(r.get(key)) is not None), None)
        forecasts[key] = forecast_record(c, config, latest)
    return {"unit": unit, "store": str(store), "n_cycles": len(runs), "cycles": cycles, "forecasts": forecasts}


def fmt(v, nd: int = 1) -> str:
    v = _num(v)
    return "-" if v is None else f"{v:.{nd}f}"


def table_lines(view: dict) -> list[str]:
    """The table `apugw trend show` prints, from the view's numbers only."""
    cols = list(PARAMETERS)
    out = [f"unit {view['unit']}: {view['n_cycles']} cycles ({view['store']})"]
    head = ["cycle", "t"] + cols + ["alarms"]
    rows = []
    for c in view["cycles"]:
        r = c["record"]
        rows.append([str(c["cycle"]), fmt(r.get("t"), 0)] + [fmt(r.get(k)) for k in cols]
                    + [",".join(r.get("alarms") or []) or "-"])
    widths = [max(len(h), *(len(r[j]) for r in rows)) for j, h in enumerate(head)]
    out.append("  ".join(h.ljust(w) for h, w in zip(head, widths)).rstrip())
    out += ["  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip() for r in rows]
    out += ["", "cycles to limit (from the newest cycle):"]
    for k, f in view["forecasts"].items():
        slope = "" if f["slope_per_cycle"] is None else f", trend {f['slope_per_cycle']:+.3g} {f['unit']}/cycle"
        out.append(f"  {k:22s} limit {'>=' if f['direction'] == 'min' else '<='} {f['limit']:g} {f['unit']}: "
                   f"{f['text']}{slope}")
    return out
