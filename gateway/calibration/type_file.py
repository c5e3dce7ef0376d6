"""`apugw calibrate`: from healthy logs of one APU type, everything the diagnosis needs for that type.

    1. decode and assemble every log (the gateway's own pipeline); refuse too few, too short or
       start-less logs;
    2. the model ([model], rated speed included; gateway.estimation.calibrate) and the measured noise
       ([ekf] r_sigma);
    3. hold every hold_out-th log out; on the others, with the fitted model, the type's reference
       ([reference], gateway.calibration.reference_fit) and the within-run signature's healthy spread
       ([classifier] healthy_sigma);
    4. refuse logs whose unit offset is far outside the others' (they do not look healthy);
    5. the trend's reference schedules and ambient corrections (gateway.trend.calibration);
    6. the held-out logs through the diagnosis with the result: a fault raised there is a false alarm,
       and the spreads are widened (x widen) until none is, at most max_widen times; the rate is reported.

The result is a TOML type file for --config (run, replay, evaluate, trend). Nothing here knows the
simulator: only recorded frames go in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gateway.calibration import reference_fit as rf
from gateway.calibration.samples import LogSamples, collect
from gateway.diagnosis.reference import N_SIG, TypeReference
from gateway.diagnosis.signature import SIGNATURE_NAMES
from gateway.errors import UsageError

MIN_LOGS = 3


@dataclass
class Calibration:
    """What `apugw calibrate` found: the tables to write and what to tell the user."""

    tables: dict                      # {"model": {...}, "ekf": {...}, "classifier": {...}, "reference": {...}}
    sources: list[str]
    fit_logs: list[str]
    held_out: list[str]
    quality: list[str] = field(default_factory=list)    # per coefficient / component lines
    warnings: list[str] = field(default_factory=list)
    held_out_alarms: int = 0
    held_out_hours: float = 0.0
    widened: int = 0
    trend_toml: str = ""                # the trend's schedules and ambient corrections (gateway.trend.calibration)


def _check_logs(paths: list, runs: list, cfg: dict, min_steady_s: float) -> None:
    if len(paths) < MIN_LOGS:
        raise UsageError(f"{len(paths)} log(s) given: calibration needs at least {MIN_LOGS} healthy cycles of the "
                         f"type (8 or more for a held-out check of the false-alarm rate)")
    step_s = float(cfg["assembly"]["step_s"])
    for p, got in zip(paths, runs):
        if not got:
            raise UsageError(f"{p}: no measurement vector could be assembled (no APU ECU frames of the DBC in it?)")
        steady = sum(sum(1 for m in r if m.u[0] in (3.0, 4.0, 5.0)) for r in got) * step_s
        if steady < min_steady_s:
            raise UsageError(f"{p}: only {steady:.1f} s of steady running (RUN/LOAD/COOLDOWN); each calibration "
                             f"log must be a whole healthy cycle with at least {min_steady_s:.0f} s of it")
        if not any(m.u[0] in (1.0, 2.0) for r in got for m in r):
            raise UsageError(f"{p}: no start (mode START/ACCEL); each calibration log must be a whole cycle")


def fit_model(paths: list, cfg: dict, min_steady_s: float = 30.0) -> tuple[dict, dict, list[str], list[str]]:
    """([model] values, [ekf] values, quality lines, warnings) from the logs' measurement vectors."""
    from gateway.estimation import calibrate as mc
    from gateway.estimation.model import ModelParams

    runs = [mc.vectors_from_log(p, cfg) for p in paths]
    _check_logs(paths, runs, cfg, min_steady_s)
    flat = [r for got in runs for r in got]
    base = ModelParams.from_config(cfg["model"])
    params = mc.calibrate(flat, base)
    sigma = mc.noise_sigmas(flat)
    values, notes = mc.clip_to_ranges({k: getattr(params, k) for k in mc.MODEL_KEYS}, cfg["model"])
    warnings = [f"model: {n}" for n in mc.at_bounds(params) + notes]
    quality = [f"model: rated speed n_ref {params.n_ref:.0f} rpm; noise sigma per channel "
               + ", ".join(f"{s:.4g}" for s in sigma)]
    model = {k: (list(v) if isinstance(v, tuple) else float(v)) for k, v in values.items()}
    r_sigma = [float(max(s, 1e-3)) for s in sigma]
    return model, {"r_sigma": r_sigma}, quality, warnings


def _reference_table(steady: dict, start: dict, cfg_ref: dict) -> dict:
    return {"calibrated": True,
            "steady_coef": np.round(steady["steady_coef"], 6).tolist(),
            "sigma_unit": np.round(steady["sigma_unit"], 6).tolist(),
            "sigma_within": np.round(steady["sigma_within"], 6).tolist(),
            "sigma_cycle": np.round(steady["sigma_cycle"], 6).tolist(),
            "start_axis": str(cfg_ref["start_axis"]),
            "start_bin_s": float(cfg_ref["start_bin_s"]),
            "start_bin_speed": float(cfg_ref["start_bin_speed"]),
            "start_mean": np.round(start["start_mean"], 6).tolist(),
            "start_sigma": np.round(np.maximum(start["start_sigma"], 1e-6), 6).tolist(),
            "start_ambient": np.round(np.asarray(start["start_ambient"]).reshape(-1, 2 * N_SIG), 6).tolist(),
            "start_tau_mean": np.round(start["tau_mean"], 4).tolist(),
            "start_tau_sigma": np.round(start["tau_sigma"], 4).tolist(),
            "start_late_z": float(cfg_ref["start_late_z"]),
            "ema_s": float(cfg_ref["ema_s"]),
            "ambient_leverage": np.round(steady["ambient_leverage"], 9).tolist(),
            "evidence_weight": float(cfg_ref["evidence_weight"])}


def _widen(tables: dict, k: float) -> None:
    ref = tables["reference"]
    for key in ("sigma_unit", "sigma_within", "start_sigma"):
        ref[key] = (np.asarray(ref[key]) * k).round(6).tolist()
    cl = tables["classifier"]
    cl["healthy_sigma"] = (np.asarray(cl["healthy_sigma"]) * k).round(6).tolist()


def _false_alarms(paths: list, cfg: dict) -> tuple[int, float, list[str]]:
    """Faults raised on held-out healthy logs: (count, hours, lines)."""
    n, hours, lines = 0, 0.0, []
    for p in paths:
        for s in collect(p, cfg):
            hours += (s.t[-1] - s.t[0]) / 3600.0
            if s.raised:
                n += len(s.raised)
                lines.append(f"{s.source}: raised {', '.join(s.raised)} (max fault score {s.fault_score.max():.3f})")
    return n, hours, lines


def calibrate_type(paths: list, cfg: dict, hold_out: int = 4, widen: float = 1.3, max_widen: int = 3,
                   quantile: float = 0.2, progress=lambda s: None) -> Calibration:
    """The whole procedure of the module docstring. cfg: the configuration to start from."""
    from gateway.config import load_config

    paths = [str(p) for p in paths]
    progress(f"model from {len(paths)} logs")
    model, ekf, quality, warnings = fit_model(paths, cfg)
    cfg1 = load_config(None, _merge(cfg, {"model": model, "ekf": ekf, "reference": {"calibrated": False}}))
    held = paths[hold_out - 1::hold_out] if hold_out > 0 and len(paths) >= 2 * hold_out else []
    fit = [p for p in paths if p not in held]
    progress(f"reference from {len(fit)} logs ({len(held)} held out)")
    logs: list[LogSamples] = [s for p in fit for s in collect(p, cfg1)]
    ema_s = float(cfg1["reference"]["ema_s"])
    try:
        steady = rf.fit_steady(logs, ema_s, quantile)
    except ValueError as exc:
        raise UsageError(f"{', '.join(fit)}: {exc}; give whole healthy cycles with steady running") from None
    start_ref = TypeReference.from_config(cfg1["reference"])
    start = rf.fit_start(logs, start_ref.start_bin, ema_s, quantile, start_ref.start_axis)
    bad = rf.unit_offset_outliers(steady["unit_offsets"])
    if bad:
        text = "; ".join(f"{steady['sources'][i]}: {SIGNATURE_NAMES[j]} {z:.1f} spreads from the other logs"
                         for i, j, z in bad)
        raise UsageError(f"these logs do not look like healthy cycles of the same type: {text}")
    tables = {"model": model, "ekf": ekf,
              "classifier": {"healthy_sigma": np.round(rf.fit_healthy_sigma(logs, quantile), 6).tolist()},
              "reference": _reference_table(steady, start, cfg1["reference"])}
    quality += _quality_lines(steady, start, tables)
    out = Calibration(tables, paths, fit, held, quality, warnings)
    progress("trend schedules and ambient corrections")
    from gateway.trend.calibration import calibrate_trend_logs
    trend = calibrate_trend_logs(paths, load_config(None, _merge(cfg, {"model": model})))
    out.trend_toml = trend.toml()
    out.quality += trend.report()
    out.warnings.append("the type's limits are not fitted: add a [trend.limits] table for this type before "
                        "forecasting with this file (apugw trend show says which are missing)")
    if held:
        for k in range(max_widen + 1):
            progress(f"held-out check {k + 1}: {len(held)} logs")
            n, hours, lines = _false_alarms(held, load_config(None, _merge(cfg, tables)))
            out.held_out_alarms, out.held_out_hours = n, hours
            if n == 0 or k == max_widen:
                out.warnings += lines
                break
            _widen(tables, widen)
            out.widened += 1
    else:
        out.warnings.append(f"no held-out check of the false-alarm rate: give at least {2 * hold_out} logs")
    return out


def _merge(cfg: dict, tables: dict) -> dict:
    """The user-settable tables of cfg (without ranges) overridden by tables, as a load_config overrides."""
    from gateway.config import strip_ranges
    base = {k: v for k, v in strip_ranges(cfg).items() if k in ("model", "ekf", "classifier", "reference")}
    for k, v in tables.items():
        base.setdefault(k, {}).update(v)
    return base


def _quality_lines(steady: dict, start: dict, tables: dict) -> list[str]:
    names = SIGNATURE_NAMES
    lines = ["reference (signature units): component, unit-to-unit spread, within-cycle, cycle-to-cycle, "
             "within-run healthy sigma"]
    hs = tables["classifier"]["healthy_sigma"]
    for j, n in enumerate(names):
        lines.append(f"  {n:14s} {steady['sigma_unit'][j]:9.3g} {steady['sigma_within'][j]:9.3g} "
                     f"{steady['sigma_cycle'][j]:9.3g} {hs[j]:9.3g}")
    lines.append(f"start reference: {len(start['start_mean'])} bins of the start's "
                 f"{'speed' if start.get('axis') == 'speed' else 'time'}")
    return lines


def type_toml(cal: Calibration) -> str:
    """The type file: the fitted tables with where they came from."""
    lines = ["# apu-gateway type file written by `apugw calibrate` from healthy logs:"]
    lines += [f"#   {s}" + ("   (held out)" if s in cal.held_out else "") for s in cal.sources]
    lines += [f"# {q}" for q in cal.quality]
    lines += [f"# warning: {w}" for w in cal.warnings]
    if cal.held_out:
        lines.append(f"# held-out check: {cal.held_out_alarms} false alarm(s) in {cal.held_out_hours:.2f} h of "
                     f"{len(cal.held_out)} healthy logs (spreads widened {cal.widened} time(s))")
    for table in ("model", "ekf", "classifier", "reference"):
        lines.append("")
        lines.append(f"[{table}]")
        for k, v in cal.tables[table].items():
            lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n" + cal.trend_toml


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(a) for a in v) + "]"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(float(v))
