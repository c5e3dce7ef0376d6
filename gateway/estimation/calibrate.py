"""Identify the model's coefficients from HEALTHY measurement vectors by least squares.

The schedules of model.py are linear in their coefficients, so each is an ordinary
least-squares fit on steady operating points (the mean of each channel over a segment
where the speed set point, load and bleed have been constant for a while, after the
lags have settled)::

    W            = w0 + w1 FuelCommand                    -> [1, cmd] [w0, w1]^T
    T - T_in     = e0 + e1 W / (Nr pr)                    -> [1, q]   [e0, e1]^T
    P            = p0 + p1 Nr + p2 Nr^2                   -> [1, Nr, Nr^2]
    V            = v0 + v2 Nr^2                           -> [1, Nr^2]

The time constants are then found one channel at a time by a grid search that minimises
the squared error between the measurement and the lag x' = s + (x - s) exp(-dt / tau)
driven by the schedule of the measured (or commanded) inputs over whole runs, start and
steps included. Only measurement vectors go in: no simulator internals (in the field,
recorded healthy cycles of the unit or the fleet do the same job).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from gateway.estimation.model import P_STD, U_CMD, U_LOAD, U_MODE, U_PAMB, U_SP, U_TIN, U_BLEED, ModelParams
from gateway.records import MeasurementVector

STEADY_MODES = (3.0, 4.0)


def _arrays(run: list[MeasurementVector]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    t = np.array([m.t for m in run])
    y = np.array([np.where(m.valid, m.y, np.nan) for m in run], float)
    u = np.array([m.u for m in run], float)
    u = _hold(u)
    return t, y, u, np.array([m.valid for m in run])


def _hold(a: np.ndarray) -> np.ndarray:
    """Forward-fill NaN rows column by column (an input holds its last valid value)."""
    a = a.copy()
    for j in range(a.shape[1]):
        col = a[:, j]
        ok = np.isfinite(col)
        if not ok.any():
            continue
        idx = np.where(ok, np.arange(len(col)), 0)
        np.maximum.accumulate(idx, out=idx)
        col[:] = col[idx]
        first = np.argmax(ok)
        col[:first] = col[first]
    return a


def steady_points(run: list[MeasurementVector], settle_s: float = 4.0, min_s: float = 3.0) -> np.ndarray:
    """Rows [N, T, P, W, V, cmd, T_in, p_amb] averaged over each steady segment of one run."""
    t, y, u, _ = _arrays(run)
    key = np.column_stack([u[:, U_MODE], np.round(u[:, U_SP]), np.round(u[:, U_LOAD]), np.round(u[:, U_BLEED])])
    change = np.any(np.diff(key, axis=0) != 0, axis=1)
    bounds = np.concatenate([[0], np.flatnonzero(change) + 1, [len(t)]])
    rows = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        if u[a, U_MODE] not in STEADY_MODES:
            continue
        sel = (t[a:b] >= t[a] + settle_s)
        if sel.sum() < 2 or t[b - 1] - (t[a] + settle_s) < min_s:
            continue
        seg_y = y[a:b][sel]
        seg_u = u[a:b][sel]
        rows.append(np.concatenate([np.nanmedian(seg_y, axis=0),
                                    [np.mean(seg_u[:, U_CMD]), np.mean(seg_u[:, U_TIN]), np.mean(seg_u[:, U_PAMB])]]))
    return np.array(rows).reshape(-1, 8)


def fit_schedules(points: np.ndarray, n_ref: float = 50500.0, nr_min: float = 0.05) -> dict[str, float]:
    """Least-squares coefficients of the four schedules from steady points (see steady_points)."""
    if len(points) < 3:
        raise ValueError(f"need at least 3 steady operating points, got {len(points)}")
    N, T, P, W, V, cmd, tin, pamb = points.T
    nr = np.maximum(N / n_ref, nr_min)
    pr = pamb / P_STD

    def ls(A, b):
        ok = np.all(np.isfinite(A), axis=1) & np.isfinite(b)
        return np.linalg.lstsq(A[ok], b[ok], rcond=None)[0]

    one = np.ones_like(N)
    w0, w1 = ls(np.column_stack([one, cmd]), W)
    e0, e1 = ls(np.column_stack([one, W / (nr * pr)]), T - tin)
    p0, p1, p2 = ls(np.column_stack([one, nr, nr * nr]), P)
    v0, v2 = ls(np.column_stack([one, nr * nr]), V)
    return {k: float(v) for k, v in dict(w0=w0, w1=w1, e0=e0, e1=e1, p0=p0, p1=p1, p2=p2, v0=v0, v2=v2).items()}


def _lag_error(t, target, meas, tau) -> float:
    x = meas[np.flatnonzero(np.isfinite(meas))[0]] if np.isfinite(meas).any() else 0.0
    err, n = 0.0, 0
    for k in range(1, len(t)):
        e = math.exp(-(t[k] - t[k - 1]) / tau)
        s = target[k - 1]
        x = s + (x - s) * e
        if math.isfinite(meas[k]):
            err += (meas[k] - x) ** 2
            n += 1
    return err / max(n, 1)


def fit_time_constants(runs: list[list[MeasurementVector]], params: ModelParams,
                       grid: np.ndarray | None = None) -> dict[str, float]:
    """Grid search of tau_n, tau_w, tau_t, tau_p, tau_v on whole healthy runs."""
    grid = np.geomspace(0.05, 10.0, 25) if grid is None else grid
    p = params
    cost = {k: np.zeros(len(grid)) for k in ("tau_n", "tau_w", "tau_t", "tau_p", "tau_v")}
    for run in runs:
        t, y, u, _ = _arrays(run)
        N, T, P, W, V = y.T
        Ns = _smooth(N, 25)
        Ws = _smooth(W, 5)
        nr = np.maximum(Ns / p.n_ref, p.nr_min)
        pr = u[:, U_PAMB] / P_STD
        targets = {
            "tau_n": (u[:, U_SP], N),
            "tau_w": (p.w0 + p.w1 * u[:, U_CMD], W),
            "tau_t": (u[:, U_TIN] + p.e0 + p.e1 * Ws / (nr * pr), T),
            "tau_p": (p.p0 + p.p1 * nr + p.p2 * nr * nr, P),
            "tau_v": (p.v0 + p.v2 * nr * nr, V),
        }
        for k, (target, meas) in targets.items():
            target = np.nan_to_num(target, nan=float(np.nanmean(target)))
            cost[k] += [_lag_error(t, target, meas, g) for g in grid]
    return {k: float(grid[int(np.argmin(c))]) for k, c in cost.items()}


def _smooth(a: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average ignoring NaN."""
    ok = np.isfinite(a)
    v = np.where(ok, a, 0.0)
    k = np.ones(n)
    num = np.convolve(v, k, mode="same")
    den = np.convolve(ok.astype(float), k, mode="same")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan)


def calibrate(runs: list[list[MeasurementVector]], base: ModelParams | None = None) -> ModelParams:
    """Schedules by least squares on the steady points of all runs, then the time constants."""
    base = base or ModelParams()
    points = np.vstack([steady_points(r) for r in runs])
    params = replace(base, **fit_schedules(points, base.n_ref, base.nr_min))
    return replace(params, **fit_time_constants(runs, params))


def noise_sigmas(runs: list[list[MeasurementVector]]) -> np.ndarray:
    """Robust per-channel noise sigma from first differences in steady segments (MAD / sqrt 2)."""
    d = []
    for run in runs:
        t, y, u, _ = _arrays(run)
        steady = np.isin(u[:, U_MODE], STEADY_MODES)
        dy = np.diff(y, axis=0)[steady[1:] & steady[:-1]]
        d.append(dy)
    dy = np.vstack(d)
    med = np.nanmedian(dy, axis=0)
    return 1.4826 * np.nanmedian(np.abs(dy - med), axis=0) / math.sqrt(2.0)
