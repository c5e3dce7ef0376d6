"""TrendMonitor: a pipeline observer that writes the per-cycle trend record and the in-run fault forecast.

    mon = TrendMonitor(config, sink)          # registers /apu/trend and /apu/forecast on the sink
    pipe.observers.append(mon.on_step)        # after every diagnosis step
    mon.finish(t)                             # end of the log / run: the run record
    mon.events()                              # the forecasts a timeline shows (ForecastEvent)

No I/O of its own (records go to the sink). Everything comes from the diagnosis step (the EKF's
state and std) and the measurement vector's inputs; every number from gateway/data/trend.toml.

Per-cycle record (kind "run", at shutdown or finish; kind "start" when the start completes):

- peak start EGT: max of the EGT estimate while the mode is START/ACCEL; time to 95 %: start command
  to the first speed estimate >= 95 % of n_ref.
- Steady running (mode RUN/LOAD, speed within steady_speed_band of 100 %, steady_hold_s after any
  mode/load/bleed change): the health parameters averaged (value, mean EKF std, scatter).
- Corrected to the reference point on a standard day (theta = T_in / 288.15, delta = p_amb / 101.325)
  with the gateway's own schedules (gateway.estimation.model): the health parameter is what the unit
  does beyond its schedule, so the reference value is the schedule at the reference point plus it::

      W_s(L, B, delta, theta) = (f_d + f_b B/100) delta / sqrt(theta) + f_c + f_l L   (the type's fuel
                schedule at 100 %, trend.toml)
      W_ref   = mean(W / W_s(actual conditions)) * W_s(L_ref, B_ref, 1, 1)
      EGT_ref = e0 + et 288.15 + e1 W_ref + eb B_ref + el L_ref + mean(egt_offset)
      margin  = egt_running_limit_k - EGT_ref
      P_100   = p0 + p1 + p2 + mean(oil_offset);  V_100 = v0 + v2 + mean(vib_excess)

  then each of these (and the start parameters) less the type's residual ambient and load dependence
  c . [T_in - 288.15, h_p, L - L_ref, B - B_ref] ([trend.correction], gateway.trend.correction; the
  schedule-only values are kept under "uncorrected"). The schedules and corrections of a type are fitted
  from its healthy logs by gateway.trend.calibration.

In-run forecast (/apu/forecast, at most every period_s, while step.alarms names a fault with a health
parameter): magnitude = parameter - its mean over healthy steady running before the alarm (0 if none);
growth rate = LS slope of 1 Hz samples over growth_window_s with its standard error (times
sqrt(correlation_inflation): the samples of a filtered estimate are correlated); time to limit =
gap / rate, interval gap / (rate +- z se) (no late end when rate - z se <= 0).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from statistics import NormalDist

from gateway.estimation.model import HEALTH_NAMES, STATE_NAMES, ModelParams
from gateway.trend import correction, schemas
from gateway.trend.events import ForecastEvent, is_news

T_STD = 288.15
P_STD = 101.325
I_N, I_T, I_P, I_W, I_V = range(5)
IDX = {n: i for i, n in enumerate(STATE_NAMES)}
MODE_OFF, MODE_START, MODE_ACCEL, MODE_RUN, MODE_LOAD, MODE_COOLDOWN, MODE_SHUTDOWN = range(7)
# u indices (gateway.contract.INPUTS order)
U_MODE, U_SP, U_CMD, U_LOAD, U_BLEED, U_STARTER, U_TIN, U_PAMB = range(8)

# fault -> (health parameter, direction of the limit)
FAULT_PARAMETER = {
    "egt_overtemp": ("egt_offset", "max"),
    "oil_pressure_drop": ("oil_offset", "min"),
    "high_vibration": ("vib_excess", "max"),
    "fuel_flow_anomaly": ("fuel_metering", "abs"),
}


def _f(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


class _RunAccumulator:
    """Sums over the steady samples of one run."""

    def __init__(self):
        self.n = 0
        self.dt_sum = 0.0
        self.h_sum = np.zeros(len(HEALTH_NAMES))
        self.h_sq = np.zeros(len(HEALTH_NAMES))
        self.var_sum = np.zeros(len(HEALTH_NAMES))
        self.tin = self.pamb = self.load = self.bleed = 0.0
        self.fuel_ratio = 0.0                              # sum of W / W_schedule
        self.alarms: set[str] = set()

    def add(self, dt, h, hstd, tin, pamb, fuel_ratio, load, bleed):
        self.n += 1
        self.dt_sum += dt
        self.h_sum += h
        self.h_sq += h * h
        self.var_sum += hstd * hstd
        self.tin += tin
        self.pamb += pamb
        self.load += load
        self.bleed += bleed
        self.fuel_ratio += fuel_ratio


class TrendMonitor:
    def __init__(self, config: dict, sink):
        self.sink = sink
        tc = config["trend"]
        self.tc, self.lim, self.fc = tc, tc["limits"], tc["forecast"]
        self.p = ModelParams.from_config(config["model"])
        self.n_ref = float(self.p.n_ref)
        sink.add_channel("/apu/trend", schemas.trend())
        sink.add_channel("/apu/forecast", schemas.forecast())
        self.records: list[dict] = []       # what was written to /apu/trend
        self.forecasts: list[dict] = []     # what was written to /apu/forecast (kept for events())
        self._events: list[ForecastEvent] = []
        self._reset_cycle()
        self._last_t: float | None = None
        self._prev_mode: float | None = None
        self._prev_load = self._prev_bleed = None
        self._last_change_t = -math.inf
        # in-run forecast state
        self._baseline_sum = np.zeros(len(HEALTH_NAMES))
        self._baseline_n = 0
        self._active: dict[str, dict] = {}
        self._next_forecast = -math.inf
        self._sample_next = -math.inf
        self._samples: deque = deque()
        self._z = NormalDist().inv_cdf(0.5 + float(self.fc["interval_level"]) / 2.0)
        # the per-step thresholds, as floats once (on_step runs at every estimator step)
        self._load_step_kw = float(tc["load_step_kw"])
        self._bleed_step_pct = float(tc["bleed_step_pct"])
        self._start_speed_fraction = float(tc["start_speed_fraction"])
        self._steady_speed_band = float(tc["steady_speed_band"])
        self._steady_hold_s = float(tc["steady_hold_s"])
        self._corrections = {k: [float(c) for c in v] for k, v in tc.get("correction", {}).items()
                             if not k.endswith("_range")}
        self.samples: list[tuple] | None = None   # a list: every steady sample (W, L, B, T_in, p_amb) kept
        self._w_sched_ref = self._fuel_schedule(float(tc["reference_load_kw"]), float(tc["reference_bleed_pct"]),
                                                1.0, 1.0)
        s0_ref = self._egt_schedule_ref(self._w_sched_ref)
        self._param_limit = {
            "egt_offset": float(self.lim["egt_running_limit_k"]) - s0_ref,
            "oil_offset": float(self.lim["oil_pressure_min_kpa"]) - (self.p.p0 + self.p.p1 + self.p.p2),
            "vib_excess": float(self.lim["vibration_max_mm_s"]) - (self.p.v0 + self.p.v2),
            "fuel_metering": float(self.lim["fuel_metering_limit"]),
        }

    # -- helpers --------------------------------------------------------------------------------
    def _egt_schedule_ref(self, w_ref: float) -> float:
        p, tc = self.p, self.tc
        return (p.e0 + p.et * T_STD + p.e1 * w_ref + p.eb * float(tc["reference_bleed_pct"])
                + p.el * float(tc["reference_load_kw"]))

    def _reset_cycle(self) -> None:
        self.acc = _RunAccumulator()
        self.t_start: float | None = None
        self.peak_start_egt: float | None = None
        self.t95: float | None = None
        self.start_done = False
        self.start_record: dict | None = None
        self.cycle_has_data = False

    # -- the pipeline calls these -----------------------------------------------------------------
    def on_step(self, m, step) -> None:
        t = float(step.t)
        x, sd = step.state, step.std
        xl = x.tolist()           # plain floats: numpy's per-element indexing costs more than the arithmetic
        _, _, ul, uvl = m.lists()
        mode = ul[U_MODE] if uvl[U_MODE] else (self._prev_mode if self._prev_mode is not None else -1.0)
        dt = 0.0 if self._last_t is None else min(max(t - self._last_t, 0.0), 1.0)
        self._last_t = t
        prev = self._prev_mode
        load = ul[U_LOAD] if uvl[U_LOAD] else (self._prev_load or 0.0)
        bleed = ul[U_BLEED] if uvl[U_BLEED] else (self._prev_bleed or 0.0)
        if prev is None or mode != prev or \
                (self._prev_load is not None and abs(load - self._prev_load) > self._load_step_kw) or \
                (self._prev_bleed is not None and abs(bleed - self._prev_bleed) > self._bleed_step_pct):
            self._last_change_t = t
            self._prev_load, self._prev_bleed = load, bleed
        self._prev_mode = mode
        # end of a run: shutdown after running
        if mode in (MODE_SHUTDOWN, MODE_OFF) and prev not in (MODE_SHUTDOWN, MODE_OFF, None) and self.cycle_has_data:
            self._emit_run(t, "shutdown")
        # the start
        if mode in (MODE_START, MODE_ACCEL):
            if self.t_start is None and prev in (None, MODE_OFF, MODE_SHUTDOWN, MODE_START) and not self.start_done:
                self.t_start = t
            if self.t_start is not None and not self.start_done:
                self.cycle_has_data = True
                egt = xl[I_T]
                if self.peak_start_egt is None or egt > self.peak_start_egt:
                    self.peak_start_egt = egt
        if self.t_start is not None and not self.start_done and self.t95 is None and \
                xl[I_N] >= self._start_speed_fraction * self.n_ref:
            self.t95 = t - self.t_start
        if self.t_start is not None and not self.start_done and mode in (MODE_RUN, MODE_LOAD, MODE_COOLDOWN):
            self.start_done = True
            self._emit_start(t, True)
        # steady running
        steady = (mode in (MODE_RUN, MODE_LOAD) and abs(xl[I_N] / self.n_ref - 1.0) <= self._steady_speed_band
                  and t - self._last_change_t >= self._steady_hold_s and not (uvl[U_STARTER] and ul[U_STARTER] > 0.5))
        h = x[5:]
        if steady:
            self.cycle_has_data = True
            tin = ul[U_TIN] if uvl[U_TIN] else T_STD
            pamb = ul[U_PAMB] if uvl[U_PAMB] else P_STD
            theta, delta = tin / T_STD, pamb / P_STD
            ratio = xl[I_W] / max(self._fuel_schedule(load, bleed, delta, theta), 1e-6)
            self.acc.add(dt, h, sd[5:], tin, pamb, ratio, load, bleed)
            if self.samples is not None:
                self.samples.append((xl[I_W], load, bleed, tin, pamb))
            if not step.alarms and step.posterior[0] > 0.5:
                self._baseline_sum += h
                self._baseline_n += 1
        if step.alarms:
            self.acc.alarms.update(step.alarms)
        self._forecast(t, step, h, sd[5:])

    def finish(self, t: float) -> None:
        """End of the log or run: the run record of the cycle under way (if it has anything)."""
        if self.cycle_has_data:
            if self.t_start is not None and not self.start_done:
                self._emit_start(t, False)
            self._emit_run(t, "finish")

    def events(self) -> list[ForecastEvent]:
        """The forecasts a timeline shows (the first of each fault, then on a change of verdict or of
        more than 20 % in the time to limit), as records; ForecastEvent.text() formats one."""
        return list(self._events)

    # -- records ------------------------------------------------------------------------------------
    def _start_fields(self) -> dict:
        return {"t_start": _f(self.t_start), "peak_start_egt_k": _f(self.peak_start_egt),
                "time_to_95_s": _f(self.t95), "start_complete": self.start_done if self.t_start is not None else None}

    def _emit_start(self, t: float, complete: bool) -> None:
        rec = {"t": t, "kind": "start", **self._start_fields(), "end": "start_complete" if complete else "finish"}
        rec["start_complete"] = complete
        self.start_record = rec
        self._write(rec)

    def _fuel_schedule(self, load: float, bleed: float, delta: float, theta: float) -> float:
        tc = self.tc
        return ((float(tc["fuel_drag_kgh"]) + float(tc["fuel_bleed_kgh"]) * bleed / 100.0) * delta / math.sqrt(theta)
                + float(tc["fuel_const_kgh"]) + float(tc["fuel_per_kw"]) * load)

    def _emit_run(self, t: float, end: str) -> None:
        acc = self.acc
        rec = {"t": t, "kind": "run", **self._start_fields(), "end": end, "alarms": sorted(acc.alarms)}
        steady_s = acc.dt_sum
        rec["steady_s"] = steady_s
        if acc.n > 0 and steady_s >= float(self.tc["min_steady_s"]):
            n = acc.n
            mean = acc.h_sum / n
            scatter = np.sqrt(np.maximum(acc.h_sq / n - mean * mean, 0.0))
            std = np.sqrt(acc.var_sum / n)
            tin, pamb = acc.tin / n, acc.pamb / n
            rec["inlet_temp_k"], rec["ambient_pressure_kpa"], rec["theta"] = tin, pamb, tin / T_STD
            rec["pressure_altitude_km"] = correction.pressure_altitude_km(pamb)
            rec["load_kw"], rec["bleed_pct"] = acc.load / n, acc.bleed / n
            rec["health"] = {name: {"value": float(mean[i]), "std": float(std[i]), "scatter": float(scatter[i])}
                             for i, name in enumerate(HEALTH_NAMES)}
            w_ref = acc.fuel_ratio / n * self._w_sched_ref
            rec["fuel_flow_ref_kgh"] = w_ref
            w_use = w_ref
            p = self.p
            egt_ref = self._egt_schedule_ref(w_use) + float(mean[IDX["egt_offset"] - 5])
            rec["egt_ref_k"] = egt_ref
            rec["egt_margin_k"] = float(self.lim["egt_running_limit_k"]) - egt_ref
            rec["oil_pressure_ref_kpa"] = p.p0 + p.p1 + p.p2 + float(mean[IDX["oil_offset"] - 5])
            rec["vibration_100_mm_s"] = p.v0 + p.v2 + float(mean[IDX["vib_excess"] - 5])
            self._correct(rec)
        else:
            for k in ("inlet_temp_k", "ambient_pressure_kpa", "theta", "pressure_altitude_km", "load_kw",
                      "bleed_pct", "egt_ref_k", "egt_margin_k", "oil_pressure_ref_kpa", "vibration_100_mm_s",
                      "fuel_flow_ref_kgh"):
                rec[k] = None
            rec["health"] = {}
        self._write(rec)
        self._reset_cycle()
        self.cycle_has_data = False

    def _correct(self, rec: dict) -> None:
        """The type's ambient and load corrections (gateway.trend.correction); the values the schedules
        alone give are kept under "uncorrected"."""
        x = correction.regressors(rec, float(self.tc["reference_load_kw"]), float(self.tc["reference_bleed_pct"]))
        raw = {k: rec.get(k) for k in correction.CORRECTED}
        rec["uncorrected"] = raw
        rec.update(correction.correct(raw, x, self._corrections))
        if rec["egt_margin_k"] is not None:
            rec["egt_ref_k"] = float(self.lim["egt_running_limit_k"]) - rec["egt_margin_k"]

    def _write(self, rec: dict) -> None:
        self.records.append(rec)
        self.sink.json("/apu/trend", rec["t"], rec)

    # -- in-run forecast ----------------------------------------------------------------------------
    def _forecast(self, t: float, step, h: np.ndarray, hstd: np.ndarray) -> None:
        faults = [f for f in step.alarms if f in FAULT_PARAMETER]
        if t >= self._sample_next:
            self._sample_next = t + 1.0
            self._samples.append((t, h.copy()))
            window = float(self.fc["growth_window_s"])
            while self._samples and self._samples[0][0] < t - window:
                self._samples.popleft()
        for f in list(self._active):
            if f not in faults:
                del self._active[f]
        for f in faults:
            if f not in self._active:
                base = self._baseline_sum / self._baseline_n if self._baseline_n else np.zeros(len(HEALTH_NAMES))
                self._active[f] = {"since": t, "baseline": base.copy(), "last_event": None}
        if not faults or t < self._next_forecast or not self.fc.get("enabled", True):
            return
        self._next_forecast = t + float(self.fc["period_s"])
        for f in faults:
            self._forecast_one(t, f, h, hstd)

    def _forecast_one(self, t: float, fault: str, h: np.ndarray, hstd: np.ndarray) -> None:
        name, direction = FAULT_PARAMETER[fault]
        i = HEALTH_NAMES.index(name)
        act = self._active[fault]
        value = float(h[i])
        limit = self._param_limit[name]
        if direction == "abs":
            direction = "min" if value < 0 else "max"
            limit = -limit if value < 0 else limit
        rec = {"t": t, "fault": fault, "parameter": name, "value": value,
               "magnitude": value - float(act["baseline"][i]), "magnitude_std": float(hstd[i]),
               "growth_rate_per_s": None, "growth_rate_std": None, "limit": limit, "time_to_limit_s": None,
               "time_to_limit_lo_s": None, "time_to_limit_hi_s": None,
               "level": float(self.fc["interval_level"]), "status": "settling"}
        pts = [(ts, hv[i]) for ts, hv in self._samples if ts >= act["since"] - 2.0]
        toward = -1.0 if direction == "min" else 1.0
        gap = limit - value
        if toward * gap <= 0:
            rec["status"], rec["time_to_limit_s"], rec["time_to_limit_lo_s"], rec["time_to_limit_hi_s"] = \
                "at_limit", 0.0, 0.0, 0.0
        elif t - act["since"] >= float(self.fc["min_fault_s"]) and len(pts) >= 4:
            a = np.array(pts, float)
            tt = a[:, 0] - a[:, 0].mean()
            sxx = float(np.sum(tt * tt))
            slope = float(np.sum(tt * (a[:, 1] - a[:, 1].mean())) / sxx)
            resid = a[:, 1] - a[:, 1].mean() - slope * tt
            s2 = float(np.sum(resid * resid) / max(len(a) - 2, 1))
            se = math.sqrt(s2 / sxx * float(self.fc["correlation_inflation"]))
            rec["growth_rate_per_s"], rec["growth_rate_std"] = slope, se
            rate = toward * slope            # > 0: growing toward the limit
            z = self._z
            if rate > z * se and rate > 0:
                g = abs(gap)
                rec["status"] = "growing"
                rec["time_to_limit_s"] = g / rate
                rec["time_to_limit_lo_s"] = g / (rate + z * se)
                rec["time_to_limit_hi_s"] = g / (rate - z * se) if rate - z * se > 0 else None
            else:
                rec["status"] = "steady"
        self.forecasts.append(rec)
        self.sink.json("/apu/forecast", t, rec)
        self._timeline_event(rec, act)

    def _timeline_event(self, rec: dict, act: dict) -> None:
        """Keep the forecast for the timeline when it is news (gateway.trend.events.is_news)."""
        if rec["status"] == "settling":
            return
        event = ForecastEvent.from_record(rec)
        if is_news(event, act["last_event"]):
            act["last_event"] = event
            self._events.append(event)
