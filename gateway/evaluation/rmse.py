"""RMSE of the raw measurement and of the EKF estimate against the simulator's truth (Table 1)."""

from __future__ import annotations

import math

import numpy as np

from gateway.contract import MEASURED_NAMES

TABLE1 = ("rotor_speed", "egt", "oil_pressure")


def _series(records: list[dict], key_path: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(t, value) of the records where the value at key_path is present (not None)."""
    t, v = [], []
    for r in records:
        x = r
        for k in key_path:
            x = x.get(k) if isinstance(x, dict) else None
            if x is None:
                break
        if x is not None:
            t.append(r["t"])
            v.append(x)
    return np.asarray(t, float), np.asarray(v, float)


def _interp(series: tuple[np.ndarray, np.ndarray], times: np.ndarray) -> np.ndarray:
    tt, tv = series
    if len(tt) == 0:
        return np.full(len(times), np.nan)
    return np.interp(times, tt, tv, left=np.nan, right=np.nan)


def truth_at(truth: list[dict], name: str, times: np.ndarray) -> np.ndarray:
    """Truth of `name` at `times`, linearly interpolated (truth is sampled at the plant's output rate)."""
    return _interp(_series(truth, (name,)), times)


def rmse_table(measurements: list[dict], estimates: list[dict], truth: list[dict],
               names=TABLE1, t_from: float | None = None) -> dict:
    """{name: {"raw": rmse, "ekf": rmse, "reduction_pct": %, "n": samples}}.

    raw  = sqrt(mean((y_k - x_true(t_k))^2)) over the measurement vectors where y is valid,
    ekf  = sqrt(mean((x_hat_k - x_true(t_k))^2)) over the same vectors' estimates,
    reduction_pct = 100 (1 - ekf / raw).
    """
    return rmse_from_series({n: _series(measurements, (n,)) for n in names},
                            {n: _series(estimates, ("state", n)) for n in names},
                            {n: _series(truth, (n,)) for n in names}, names, t_from)


def rmse_from_series(meas: dict, est: dict, truth: dict, names=TABLE1, t_from: float | None = None) -> dict:
    """rmse_table on per-parameter (t, value) arrays: meas[n], est[n], truth[n]."""
    out = {}
    for n in names:
        tm, ym = meas[n]
        te, xe = est[n]
        if t_from is not None:
            km, ke = tm >= t_from, te >= t_from
            tm, ym, te, xe = tm[km], ym[km], te[ke], xe[ke]
        common = np.intersect1d(np.round(tm, 6), np.round(te, 6))
        km = np.isin(np.round(tm, 6), common)
        ke = np.isin(np.round(te, 6), common)
        truth_n = truth[n]                  # once for both interpolations
        tr_m = _interp(truth_n, tm[km])
        tr_e = _interp(truth_n, te[ke])
        em = ym[km] - tr_m
        ee = xe[ke] - tr_e
        em, ee = em[~np.isnan(em)], ee[~np.isnan(ee)]
        raw = float(math.sqrt(np.mean(em ** 2))) if len(em) else float("nan")
        ekf = float(math.sqrt(np.mean(ee ** 2))) if len(ee) else float("nan")
        out[n] = {"raw": raw, "ekf": ekf, "reduction_pct": 100.0 * (1.0 - ekf / raw) if raw > 0 else float("nan"),
                  "n": int(len(em))}
    return out


class Table1Series:
    """The series rmse_table reads from /apu/measurement, /apu/estimate and the truth records,
    collected straight from the measurement vectors, diagnosis steps and truth dicts, without the
    records: a measurement where it is valid, an estimate where it is finite, on every
    `estimator_every_n`-th step as the pipeline logs them, a truth value where present. Same values,
    so `table()` equals rmse_table on the records."""

    def __init__(self, names=TABLE1, estimator_every_n: int = 1):
        self.names = tuple(names)
        self.every_n = int(estimator_every_n)
        self._mi = [MEASURED_NAMES.index(n) for n in self.names]
        self._state_names = None
        self._steps = 0
        self.meas = [([], []) for _ in self.names]
        self.est = [([], []) for _ in self.names]
        # per name, (index or name, the append of its times, of its values): bound once, not looked up per step
        self._meas_appends = [(i, ts.append, vs.append) for i, (ts, vs) in zip(self._mi, self.meas)]
        self._est_appends: list = []
        self.truth = [([], []) for _ in self.names]
        self._truth_appends = [(n, ts.append, vs.append) for n, (ts, vs) in zip(self.names, self.truth)]

    def add_step(self, m, step) -> None:
        t = m.t
        y, ok, _, _ = m.lists()
        for i, add_t, add_v in self._meas_appends:
            if ok[i]:
                add_t(t)
                add_v(y[i])
        self._steps += 1
        if self._steps % self.every_n:
            return
        if step.state_names is not self._state_names:
            self._state_names = step.state_names
            xi = [list(step.state_names).index(n) for n in self.names]
            self._est_appends = [(i, ts.append, vs.append) for i, (ts, vs) in zip(xi, self.est)]
        x = step.state
        x = x.tolist() if type(x) is np.ndarray else np.asarray(x, float).tolist()
        t = step.t
        for i, add_t, add_v in self._est_appends:
            v = x[i]
            if math.isfinite(v):
                add_t(t)
                add_v(v)

    def add_truth(self, rec: dict) -> None:
        t = rec["t"]
        for n, add_t, add_v in self._truth_appends:
            v = rec.get(n)
            if v is not None:
                add_t(t)
                add_v(v)

    def table(self, t_from: float | None = None) -> dict:
        def arrays(cols):
            return {n: (np.asarray(ts, float), np.asarray(vs, float)) for n, (ts, vs) in zip(self.names, cols)}
        return rmse_from_series(arrays(self.meas), arrays(self.est), arrays(self.truth), self.names, t_from)
