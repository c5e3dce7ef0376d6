"""Calibration of the trend of one APU type from its healthy logs: the reference fuel schedule and the
ambient and load corrections of every trended parameter (the `[trend]` part of a type file).

    cal = calibrate_trend_logs(paths, config)   # config: the type's [model] already in it
    text = cal.toml()                            # [trend] + [trend.correction], limits as a reminder
    for line in cal.report(): print(line)        # residual scatter per parameter, before and after

1. Fuel schedule at 100 % speed, least squares over every steady sample of the healthy cycles (the
   samples the TrendMonitor averages: its steady criterion, its fuel-flow estimate)::

       W = f_d (delta / sqrt(theta)) + f_b (B / 100)(delta / sqrt(theta)) + f_c + f_l L

2. The run records are made again with that schedule and no correction, then per parameter y (the
   keys of gateway.trend.correction.CORRECTED) ordinary least squares over the healthy cycles::

       y_i = b0 + c . x_i + e_i,    x = [T_in - 288.15, h_p, L - L_ref, B - B_ref]

   (start parameters: T_in and h_p only; a regressor with no spread over the cycles is left out, its c
   0; fewer than 2 (k + 1) cycles for k regressors: the load and bleed terms are left out, fewer than 6:
   no correction). Cov(c) = s^2 (X^T X)^-1, s^2 = sum e^2 / (n - k - 1). A coefficient is kept only
   where it stands out: the least significant term with |c| < SIGNIFICANCE * se(c) is dropped and the
   rest refitted, until every term left stands out. The correction is applied at the reference point
   (x = 0), usually outside the cycles' own range (a short cycle's steady running averages 15-25 kW
   against a 45 kW reference): a coefficient that is noise (12 units' offsets by chance correlated
   with their loads) times that lever arm is a bias of the corrected level (seen on apu36's oil
   pressure: c = 0.71 +- 0.37 kPa/kW made every corrected reading ~18 kPa high).

Scatter of a parameter: the standard deviation over the healthy cycles (ddof 1) of its value with the
configuration it was given, with the fitted schedule, and corrected (y - c . x; in-sample).
Pure functions over samples and records (fit_fuel_schedule, fit_correction); the replay of the logs
through the gateway's pipeline is the shell (replay_trend, calibrate_trend_logs).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gateway.errors import UsageError
from gateway.trend import correction as corr

FUEL_KEYS = ("fuel_drag_kgh", "fuel_bleed_kgh", "fuel_const_kgh", "fuel_per_kw")
UNITS = {"egt_margin_k": "K", "oil_pressure_ref_kpa": "kPa", "vibration_100_mm_s": "mm/s",
         "fuel_flow_ref_kgh": "kg/h", "peak_start_egt_k": "K", "time_to_95_s": "s"}
MIN_CYCLES = 6
SIGNIFICANCE = 3.0       # a correction term is kept when |c| >= SIGNIFICANCE se(c)


@dataclass(frozen=True)
class FuelSchedule:
    """W = (drag + bleed B/100) delta/sqrt(theta) + const + per_kw L at 100 % speed [kg/h]."""

    drag_kgh: float
    bleed_kgh: float
    const_kgh: float
    per_kw: float
    n_samples: int
    rms_kgh: float
    kept: tuple[str, ...] = ()                           # not identifiable from the samples: as given

    def table(self) -> dict[str, float]:
        return dict(zip(FUEL_KEYS, (self.drag_kgh, self.bleed_kgh, self.const_kgh, self.per_kw)))


@dataclass(frozen=True)
class ParameterCorrection:
    key: str
    coefficients: tuple[float, float, float, float]     # per K, per km, per kW, per %
    std_errors: tuple[float, float, float, float]       # 0 where not fitted
    fitted: tuple[bool, bool, bool, bool]               # in the regression
    n: int
    scatter_given: float | None                         # sd with the configuration the logs were given
    scatter_schedule: float                             # sd with the fitted schedule, not corrected
    scatter_corrected: float                            # sd of y - c . x
    kept: tuple[bool, bool, bool, bool] = (False,) * 4  # fitted and standing out (the others' c is 0)


@dataclass
class TrendCalibration:
    schedule: FuelSchedule
    corrections: dict[str, ParameterCorrection]
    n_cycles: int
    sources: list[str] = field(default_factory=list)

    def coefficients(self) -> dict[str, list[float]]:
        """[trend.correction] of every corrected parameter (zeros where none was fitted: a type file must
        not inherit another type's corrections)."""
        return {k: [float(v) for v in self.corrections[k].coefficients] if k in self.corrections else [0.0] * 4
                for k in corr.CORRECTED}

    def table(self) -> dict:
        """The [trend] table (schedule and corrections) as a config override."""
        return {**self.schedule.table(), "correction": self.coefficients()}

    def report(self) -> list[str]:
        """Human-readable lines: the schedule, and per parameter its scatter and its corrections."""
        s = self.schedule
        lines = [f"trend: fuel schedule W = ({s.drag_kgh:.4g} + {s.bleed_kgh:.4g} B/100) delta/sqrt(theta) "
                 f"{s.const_kgh:+.4g} {s.per_kw:+.4g} L kg/h ({s.n_samples} steady samples, rms {s.rms_kgh:.3g} kg/h"
                 + (f"; kept from the configuration, the logs cannot tell: {', '.join(s.kept)})" if s.kept else ")"),
                 f"trend: residual scatter over {self.n_cycles} healthy cycles (sd): given config -> fitted "
                 f"schedule -> corrected"]
        if not self.corrections:
            lines.append("  no correction fitted: too few cycles with steady running (corrections written as 0)")
        for k, c in self.corrections.items():
            u = UNITS[k]
            given = "-" if c.scatter_given is None else f"{c.scatter_given:.3g}"
            terms = ", ".join(f"{v:+.3g} +- {e:.2g} {u}/{ru}" for v, e, ru, f in
                              zip(c.coefficients, c.std_errors, corr.REGRESSOR_UNITS, c.kept) if f) or "none"
            dropped = [ru for ru, f, kp in zip(corr.REGRESSOR_UNITS, c.fitted, c.kept) if f and not kp]
            if dropped:
                terms += f"; per {', '.join(dropped)}: within {SIGNIFICANCE:g} se of 0, not applied"
            lines.append(f"  {k:22s} {given} -> {c.scatter_schedule:.3g} -> {c.scatter_corrected:.3g} {u}"
                         f"  (n {c.n}; corrections {terms})")
        return lines

    def toml(self) -> str:
        lines = ["", "# The trend's reference schedule and corrections, fitted by gateway.trend.calibration on "
                 f"{self.n_cycles} healthy cycles:"]
        lines += [f"#   {s}" for s in self.sources]
        lines += ["# " + ln.strip() for ln in self.report()]
        lines.append("[trend]")
        lines += [f"{k} = {float(v)!r}" for k, v in self.schedule.table().items()]
        lines += ["", "[trend.correction]",
                  "# per K of inlet temperature, per km of pressure altitude, per kW of load, per % of bleed"]
        for k, c in self.coefficients().items():
            lines.append(f"{k} = [{', '.join(repr(v) for v in c)}]")
        lines += ["", "# Limits are per APU type: the forecast refuses this file until [trend.limits] holds the",
                  "# type's own (from its maintenance manual), e.g.:",
                  "# [trend.limits]", "# egt_running_limit_k = ...", "# egt_start_limit_k = ...",
                  "# start_time_limit_s = ...", "# oil_pressure_min_kpa = ...", "# vibration_max_mm_s = ..."]
        return "\n".join(lines) + "\n"


# -- the functional core ------------------------------------------------------------------------------
def fit_fuel_schedule(samples, given: dict | None = None) -> FuelSchedule:
    """Least squares of the fuel schedule over steady samples (W, L, B, T_in, p_amb). A coefficient the
    samples cannot tell (no spread of air density, no bleed, one load) keeps its value in `given` (the
    [trend] table the calibration started from) and is named in `kept`; without `given`, an error."""
    a = np.asarray(samples, float).reshape(-1, 5)
    a = a[np.all(np.isfinite(a), axis=1)]
    if len(a) < 20:
        raise UsageError(f"only {len(a)} steady samples in the healthy logs: the trend's fuel schedule needs "
                         f"steady running at 100 % speed (RUN/LOAD)")
    w, load, bleed, tin, pamb = a.T
    air = (pamb / corr.P_STD) / np.sqrt(tin / corr.T_STD)
    X = np.column_stack([air, bleed / 100.0 * air, np.ones(len(a)), load])
    spread = (np.ptp(air) > 0.01, np.ptp(bleed) > 5.0, True, np.ptp(load) > 5.0)
    free = [j for j in range(4) if spread[j]]
    if len(free) < 4 and given is None:
        raise UsageError("the healthy logs do not vary ambient, bleed and load enough to fit the trend's fuel "
                         "schedule: give cycles at different inlet temperatures or altitudes, with and without "
                         "bleed and at several generator loads")
    c = np.array([float(given[k]) if given is not None else 0.0 for k in FUEL_KEYS])
    fixed = [j for j in range(4) if j not in free]
    rhs = w - X[:, fixed] @ c[fixed]
    c[free] = np.linalg.lstsq(X[:, free], rhs, rcond=None)[0]
    rms = float(np.sqrt(np.mean((w - X @ c) ** 2)))
    return FuelSchedule(*(float(v) for v in c), n_samples=len(a), rms_kgh=rms,
                        kept=tuple(FUEL_KEYS[j] for j in fixed))


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def fit_correction(records: list[dict], key: str, reference_load_kw: float, reference_bleed_pct: float,
                   given: list[dict] | None = None, significance: float = SIGNIFICANCE) -> ParameterCorrection | None:
    """OLS of `key` on the regressors over healthy run records, the terms that do not stand out
    dropped (module docstring); None: no values."""
    rows = [(r[key], corr.regressors(r, reference_load_kw, reference_bleed_pct)) for r in records]
    rows = [(y, x) for y, x in rows if _finite(y) and x is not None]
    if len(rows) < 2:
        return None
    y = np.array([r[0] for r in rows])
    x = np.array([r[1] for r in rows])
    k_max = 2 if key in corr.START_PARAMETERS else 4
    n = len(y)
    if n < MIN_CYCLES:
        k_max = 0
    elif n < 2 * (k_max + 1):
        k_max = 2
    use = [j for j in range(k_max) if np.std(x[:, j]) > 1e-9 * max(1.0, float(np.abs(x[:, j]).max()))]
    coef, se = _ols(y, x, use)
    first_se = list(se)
    kept = list(use)
    while kept:
        weak = [j for j in kept if not abs(coef[j]) >= significance * se[j]]
        if not weak:
            break
        kept.remove(min(weak, key=lambda j: abs(coef[j]) / se[j] if se[j] > 0 else 0.0))
        coef, se = _ols(y, x, kept)
    se = [se[j] if j in kept else first_se[j] for j in range(4)]
    corrected = y - x[:, :4] @ np.array(coef)
    g = [r[key] for r in (given or []) if _finite(r.get(key))]
    return ParameterCorrection(key, tuple(coef), tuple(se), tuple(j in use for j in range(4)), n,
                               float(np.std(g, ddof=1)) if len(g) > 1 else None,
                               float(np.std(y, ddof=1)), float(np.std(corrected, ddof=1)),
                               tuple(j in kept for j in range(4)))


def _ols(y: np.ndarray, x: np.ndarray, use: list[int]) -> tuple[list[float], list[float]]:
    """(c, se(c)) over the four regressors (0 outside `use`) of y = b0 + sum_use c_j x_j + e."""
    n = len(y)
    X = np.column_stack([np.ones(n)] + [x[:, j] for j in use])
    b, *_ = np.linalg.lstsq(X, y, rcond=None)
    resid = y - X @ b
    coef, se = [0.0] * 4, [0.0] * 4
    if use:
        s2 = float(resid @ resid) / max(n - len(use) - 1, 1)
        cov = s2 * np.linalg.pinv(X.T @ X)
        for i, j in enumerate(use):
            coef[j], se[j] = float(b[i + 1]), float(math.sqrt(max(cov[i + 1, i + 1], 0.0)))
    return coef, se


def fit_corrections(records: list[dict], reference_load_kw: float, reference_bleed_pct: float,
                    given: list[dict] | None = None) -> dict[str, ParameterCorrection]:
    out = {}
    for key in corr.CORRECTED:
        c = fit_correction(records, key, reference_load_kw, reference_bleed_pct, given)
        if c is not None:
            out[key] = c
    return out


def with_trend(config: dict, table: dict) -> dict:
    """A copy of `config` with `table` merged into its [trend]."""
    cfg = copy.deepcopy(config)
    for k, v in table.items():
        if isinstance(v, dict):
            cfg["trend"].setdefault(k, {}).update(v)
        else:
            cfg["trend"][k] = v
    return cfg


def healthy_runs(records: list[dict]) -> list[dict]:
    """The run records that carry the run parameters (steady running long enough)."""
    return [r for r in records if r.get("kind") == "run" and _finite(r.get("egt_margin_k"))]


# -- the shell: logs through the gateway's pipeline ----------------------------------------------------
def replay_trend(path, config: dict, keep_samples: bool = False) -> tuple[list[dict], list[tuple]]:
    """(the /apu/trend records, the steady samples when keep_samples) of one log through the gateway's
    pipeline (decode, assembly, EKF, the TrendMonitor), as `apugw replay` makes them."""
    from gateway.contract import load_database
    from gateway.pipeline import CollectingSink, Pipeline
    from gateway.recording.logfiles import read_frames
    sink = CollectingSink(keep_frames=False, topics={"/apu/trend"})
    pipe = Pipeline(load_database(), config, sink, listen_only=True, ts_source="recorded")
    if keep_samples:
        pipe.trend.samples = []
    for msg in read_frames(path, []):
        pipe.on_frame(msg)
    pipe.finish()
    return sink.records.get("/apu/trend", []), (pipe.trend.samples or [])


def calibrate_trend_logs(paths, config: dict) -> TrendCalibration:
    """The trend calibration of the type whose healthy logs are `paths` (config: its [model] in it)."""
    tc = config["trend"]
    ref_load, ref_bleed = float(tc["reference_load_kw"]), float(tc["reference_bleed_pct"])
    samples, given = [], []
    for p in paths:
        recs, s = replay_trend(p, config, keep_samples=True)
        samples.extend(s)
        given.extend(healthy_runs(recs))
    schedule = fit_fuel_schedule(samples, {k: tc[k] for k in FUEL_KEYS})
    zero = {k: [0.0, 0.0, 0.0, 0.0] for k in corr.CORRECTED}
    cfg = with_trend(config, {**schedule.table(), "correction": zero})
    # fewer than 2 cycles with enough steady running: no correction (zeros, the report shows none)
    records = [r for p in paths for r in healthy_runs(replay_trend(p, cfg)[0])]
    corrections = fit_corrections(records, ref_load, ref_bleed, given)
    return TrendCalibration(schedule, corrections, len(records), [str(Path(p)) for p in paths])
