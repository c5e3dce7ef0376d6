"""Fit the type's reference ([reference]) and the classifier's healthy spreads on healthy samples.

Steady reference theta = phi^T C, in two stages. The load, bleed and oil-temperature slopes from the
variation within the logs (each log about its own mean, pooled); then each log's mean, less those, against the ambient
[1, dT_in, dp_amb] over the logs (one point per log: the ambient is confounded with the unit there, so an
ambient slope is kept only where it stands out of the unit-to-unit spread, |b / se| >= 3). The residual
d_i of log i is its unit's offset, and::

    sigma_unit   = sqrt(sum_i d_i^2 / (n - p)) inflated for the number of logs (the chi-square bound below)
    ambient_leverage = (X^T X)^-1 of the logs' ambient design X: a new unit at ambient x has the spread
                   sigma_unit^2 (1 + x^T (X^T X)^-1 x) (the reference is less sure away from the logs)
    sigma_within = the smoothed residual's scatter about d_i (max of its RMS and its 99.9 % quantile / 3.29)
    sigma_cycle  = how much one cycle's mean moves about its unit's: the RMS over logs of (mean of the first
                   half - mean of the second half) / 2, at least cycle_fraction (0.35) of sigma_unit (logs of
                   different units cannot tell a unit's cycle-to-cycle scatter from its offset, and an
                   ambient effect the calibration could not resolve moves a unit's offset between cycles)

The inflation of a spread estimated from n samples: sqrt((n - 1) / chi2_q(n - 1)), the spread then
under-estimated with probability q at most: q = 0.05 for the spreads between logs (units: a handful of
logs, and a unit at the edge of the type is one false alarm per cycle), 0.2 for those within logs. Start reference: per bin of the
start coordinate (reference.StartCoordinate: the start's speed or its time), the logs' bin means against
their ambient [1, dT, dp] as the steady means are (_between_log: a slope only where |b / se| reaches the t
quantile at p = 0.001 of its degrees of freedom, start_slope_t: many bins are tested at once; bins
that at least 3 logs and three quarters of them reach), and the spread the RMS of each sample's smoothed deviation from that
mean, inflated likewise, and widened by how much the mean moves over one bin there (_bin_shift).

Within-run signature's healthy spread ([classifier] healthy_sigma): per component, the RMS of the
signature over settled steady samples (accel_deficit: over the start), max'd with its 99.9 % quantile /
3.29, inflated likewise, never below floor_sigma.
"""

from __future__ import annotations

import math

import numpy as np

from gateway.calibration.samples import LogSamples
from gateway.diagnosis.reference import AMBIENT, N_PHI, N_SIG, WITHIN
from gateway.diagnosis.signature import I_ACCEL

Z_999 = 3.29     # two-sided 99.9 % of a Gaussian


def inflation(n: int, quantile: float = 0.2) -> float:
    """sqrt((n - 1) / chi2_q(n - 1)): an upper bound of a spread estimated from n samples."""
    from scipy.stats import chi2
    if n < 2:
        return 3.0
    return math.sqrt((n - 1) / chi2.ppf(quantile, n - 1))


def ema(x: np.ndarray, t: np.ndarray, tau: float) -> np.ndarray:
    """y_k = y_(k-1) + (x_k - y_(k-1)) (1 - exp(-dt / tau)), y_0 = x_0, row by row (AbsoluteTest's smoothing)."""
    y = np.empty_like(x)
    y[0] = x[0]
    g = 1.0 - np.exp(-np.clip(np.diff(t), 0.0, None) / tau)
    for k in range(1, len(x)):
        y[k] = y[k - 1] + (x[k] - y[k - 1]) * g[k - 1]
    return y


def _robust_sigma(e: np.ndarray) -> np.ndarray:
    """max(RMS, q99.9(|e|) / 3.29) per column."""
    if len(e) == 0:
        return np.ones(e.shape[1])
    rms = np.sqrt(np.mean(e * e, axis=0))
    return np.maximum(rms, np.quantile(np.abs(e), 0.999, axis=0) / Z_999)


def _segments(mask: np.ndarray) -> list[slice]:
    """Contiguous runs of True."""
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(int), 0]))
    return [slice(a, b) for a, b in zip(edges[::2], edges[1::2])]


def _smoothed(x: np.ndarray, t: np.ndarray, mask: np.ndarray, tau: float) -> np.ndarray:
    """ema over each contiguous run of mask (the test restarts its smoothing when a regime begins)."""
    out = []
    for s in _segments(mask):
        out.append(ema(x[s], t[s], tau))
    return np.vstack(out) if out else np.zeros((0, x.shape[1]))


def _between_log(m: np.ndarray, amb: np.ndarray, t_min: float = 3.0) -> tuple[np.ndarray, np.ndarray, int]:
    """Stage 2 for one component: m_i ~ [1, dT_i, dp_i] b over the logs, an ambient regressor kept only
    where |b / se| >= t_min (else the unit-to-unit spread would lend it its noise). (b (3,), residuals, p)."""
    X = np.column_stack([np.ones(len(m)), amb])
    keep = [0, 1, 2]
    while True:
        Xk = X[:, keep]
        b, *_ = np.linalg.lstsq(Xk, m, rcond=None)
        r = m - Xk @ b
        dof = len(m) - len(keep)
        if dof <= 0 or len(keep) == 1:
            break
        s2 = float(r @ r) / dof
        se = np.sqrt(np.diag(np.linalg.pinv(Xk.T @ Xk)) * s2)
        tv = np.abs(b[1:]) / np.maximum(se[1:], 1e-12)
        if tv.min() >= t_min:
            break
        keep.pop(1 + int(np.argmin(tv)))
    full = np.zeros(3)
    full[keep] = b
    return full, r, len(keep)


def fit_steady(logs: list[LogSamples], ema_s: float, quantile: float = 0.2, quantile_unit: float = 0.05,
               cycle_fraction: float = 0.35) -> dict:
    """Two stages: the load and bleed slopes within the logs (pooled, each log about its own mean), then
    the logs' means against the ambient (one point per log: the ambient is confounded with the unit)."""
    logs = [s for s in logs if s.steady.sum() >= 50]
    if len(logs) < 2 or sum(int(s.steady.sum()) for s in logs) < 100:
        raise ValueError("fewer than 2 logs with settled steady running")
    dphi, dth, means_phi, means_th = [], [], [], []
    for s in logs:
        ph, th = s.phi[s.steady], s.theta[s.steady]
        means_phi.append(ph.mean(axis=0))
        means_th.append(th.mean(axis=0))
        dphi.append(ph[:, WITHIN] - ph[:, WITHIN].mean(axis=0))
        dth.append(th - th.mean(axis=0))
    dphi, dth = np.vstack(dphi), np.vstack(dth)
    nw = dphi.shape[1]
    beta = np.linalg.solve(dphi.T @ dphi + 1e-9 * np.eye(nw), dphi.T @ dth)      # (nw, N_SIG)
    means_phi, means_th = np.array(means_phi), np.array(means_th)
    m = means_th - means_phi[:, WITHIN] @ beta                                   # (n_logs, N_SIG)
    amb = means_phi[:, AMBIENT]
    C = np.zeros((N_PHI, N_SIG))
    C[WITHIN] = beta
    d = np.zeros_like(m)
    sigma_unit = np.zeros(N_SIG)
    n = len(logs)
    for j in range(N_SIG):
        b, r, p = _between_log(m[:, j], amb)
        C[0, j], C[AMBIENT.start, j], C[AMBIENT.start + 1, j] = b
        d[:, j] = r
        dof = max(n - p, 1)
        sigma_unit[j] = math.sqrt(float(r @ r) / dof) * inflation(dof + 1, quantile_unit)
    X = np.column_stack([np.ones(n), amb])
    leverage = np.linalg.pinv(X.T @ X)
    within, halves = [], []
    for s, di in zip(logs, d):
        mk = s.steady
        resid = s.theta[mk] - s.phi[mk] @ C
        full = np.zeros_like(s.theta)
        full[mk] = resid - resid.mean(axis=0)
        within.append(_smoothed(full, s.t, mk, ema_s))
        h = len(resid) // 2
        halves.append((resid[:h].mean(axis=0) - resid[h:].mean(axis=0)) / 2.0)
    k = inflation(n, quantile)
    sigma_within = _robust_sigma(np.vstack(within)) * k
    sigma_cycle = np.maximum(np.sqrt(np.mean(np.array(halves) ** 2, axis=0)) * k, cycle_fraction * sigma_unit)
    return {"steady_coef": C, "sigma_unit": sigma_unit, "sigma_within": sigma_within,
            "sigma_cycle": sigma_cycle, "unit_offsets": d, "ambient_leverage": leverage,
            "sources": [s.source for s in logs]}


def fit_start(logs: list[LogSamples], bin_width: float, ema_s: float, quantile: float = 0.05,
              axis: str = "time") -> dict:
    """The start reference on bins of bin_width of the logs' start coordinate (their samples' start_c,
    made by the Diagnoser on the configuration's start_axis)."""
    bin_s = bin_width
    per_log, amb_log = [], []
    for s in logs:
        m = s.starting
        b = np.floor(s.start_c[m] / bin_s).astype(int)
        th = s.theta[m]
        per_log.append({int(k): th[b == k].mean(axis=0) for k in np.unique(b)})
        amb_log.append(s.phi[m][:, AMBIENT].mean(axis=0) if m.any() else np.zeros(2))
    n = len(logs)
    need = max(3, int(math.ceil(0.75 * n)))
    bins, slopes = [], []
    k = 0
    while sum(k in p for p in per_log) >= need:
        mean_k, slope_k = _start_bin_ambient(per_log, amb_log, k)
        bins.append(mean_k)
        slopes.append(slope_k)
        k += 1
    if not bins:
        return {"start_mean": np.zeros((0, N_SIG)), "start_sigma": np.zeros((0, N_SIG)),
                "start_ambient": np.zeros((0, 2, N_SIG)), "axis": axis, "tau_mean": [], "tau_sigma": []}
    mean, ambient = np.array(bins), np.array(slopes)
    # each sample's smoothed deviation from the interpolated mean at its log's ambient, per bin
    from gateway.diagnosis.reference import TypeReference
    probe = TypeReference(np.zeros((N_PHI, N_SIG)), np.ones(N_SIG), np.ones(N_SIG), np.ones(N_SIG), bin_s,
                          mean, np.ones_like(mean), ema_s, True, np.zeros((3, 3)), axis, start_ambient=ambient)
    dev_by_bin: dict[int, list] = {}
    for s, amb in zip(logs, amb_log):
        m = s.starting.copy()
        idx = np.flatnonzero(m)
        expected = []
        for i in idx:
            got = probe.start(float(s.start_c[i]), tuple(amb))
            if got is None:
                m[i] = False
            else:
                expected.append(got[0])
        if not m.any():
            continue
        full = np.zeros_like(s.theta)
        full[m] = s.theta[m] - np.array(expected)
        sm = _smoothed(full, s.t, m, ema_s)
        b = np.floor(s.start_c[m] / bin_s).astype(int)
        for kk in np.unique(b):
            dev_by_bin.setdefault(int(kk), []).append(sm[b == kk])
    kf = inflation(n, quantile)
    sigma = np.array([_robust_sigma(np.vstack(dev_by_bin.get(kk, [np.ones((1, N_SIG))]))) * kf
                      for kk in range(len(mean))])
    sigma = np.sqrt(sigma ** 2 + _bin_shift(mean) ** 2)
    tau_mean, tau_sigma = _start_schedule(logs, bin_s, len(mean), kf) if axis == "speed" else ([], [])
    return {"start_mean": mean, "start_sigma": sigma, "start_ambient": ambient, "axis": axis,
            "tau_mean": tau_mean, "tau_sigma": tau_sigma}


def start_slope_t(n_logs: int, p_two_sided: float = 0.001) -> float:
    """The |t| a start bin's ambient slope must reach to be kept: Student's t quantile at p_two_sided for the
    n_logs - 3 degrees of freedom of the full fit. The start has ~26 bins x 7 components x 2 slopes, so a
    fixed |t| >= 3 would keep ~20 slopes of pure noise from 6 logs (3 dof: P(|t| > 3) = 6 %), each then
    narrowing that bin's spread to a fit of noise; at p = 0.001 about one in three runs keeps one."""
    from scipy.stats import t as student_t
    dof = n_logs - 3
    return float(student_t.ppf(1.0 - p_two_sided / 2.0, dof)) if dof >= 1 else math.inf


def _start_bin_ambient(per_log: list[dict], amb_log: list[np.ndarray], k: int) -> tuple[np.ndarray, np.ndarray]:
    """Bin k's healthy mean theta and its slopes on the ambient [dT_in / 10, dp_amb / 10]: the logs' bin means
    against their ambient (_between_log, per component: a slope only where it stands out of the spread
    between starts, |t| >= start_slope_t). (mean (N_SIG,), slopes (2, N_SIG))."""
    have = [i for i, p in enumerate(per_log) if k in p]
    y = np.array([per_log[i][k] for i in have])
    amb = np.array([amb_log[i] for i in have])
    mean, slopes = np.zeros(N_SIG), np.zeros((2, N_SIG))
    t_min = start_slope_t(len(have))
    for j in range(N_SIG):
        b, _, _ = _between_log(y[:, j], amb, t_min)
        mean[j], slopes[:, j] = b[0], b[1:]
    return mean, slopes


def _bin_shift(mean: np.ndarray) -> np.ndarray:
    """(n_bins, N_SIG) how much the mean moves over one bin about bin k, |m_(k+1) - m_(k-1)| / 2 (one-sided
    at the ends): a start that does what the type's starts do one bin earlier or later (a light-off at
    another speed) is still healthy, and where the curve is steep that is more than the calibration's
    few starts show."""
    if len(mean) < 2:
        return np.zeros_like(mean)
    padded = np.vstack([mean[:1], mean, mean[-1:]])
    return np.abs(padded[2:] - padded[:-2]) / 2.0


def _start_schedule(logs: list[LogSamples], bin_width: float, n_bins: int, kf: float,
                    floor_s: float = 0.5) -> tuple[list, list]:
    """When healthy starts reach each speed bin: the mean over logs of the time the start first entered
    bin k, and its spread (inflated, at least floor_s). A start later than that is slow or hung, and its
    theta at that speed is not a healthy start's (AbsoluteTest holds the start's evidence there)."""
    first: list[list[float]] = [[] for _ in range(n_bins)]
    for s in logs:
        m = s.starting
        if not m.any():
            continue
        b = np.floor(s.start_c[m] / bin_width).astype(int)
        tau = s.tau_start[m]
        for k in range(n_bins):
            hit = np.flatnonzero(b == k)
            if len(hit):
                first[k].append(float(tau[hit[0]]))
    mean = [float(np.mean(f)) if f else 0.0 for f in first]
    sd = [max(float(np.std(f, ddof=1)) * kf if len(f) > 1 else floor_s, floor_s) for f in first]
    return mean, sd


def fit_healthy_sigma(logs: list[LogSamples], quantile: float = 0.2, floor_sigma: float = 0.05) -> np.ndarray:
    steady = np.vstack([s.signature[s.steady] for s in logs])
    sigma = _robust_sigma(steady)
    start = np.concatenate([s.signature[s.starting, I_ACCEL] for s in logs])
    if len(start):
        sigma[I_ACCEL] = _robust_sigma(start[:, None])[0]
    return np.maximum(sigma * inflation(len(logs), quantile), floor_sigma)


def unit_offset_outliers(d: np.ndarray, z_max: float = 5.0, min_units: float = 1.0) -> list[tuple[int, int, float]]:
    """(log, component, z) where a log's mean steady deviation is more than z_max spreads of the
    other logs from their mean (leave one out) and more than min_units signature units (the smallest
    fault worth reporting) away: that log does not look like a healthy unit of the type. Needs 5 logs
    (the spread of fewer says little)."""
    out = []
    n = len(d)
    if n < 5:
        return out
    for i in range(n):
        others = np.delete(d, i, axis=0)
        sd = np.std(others, axis=0, ddof=1) * inflation(n - 1)
        gap = np.abs(d[i] - others.mean(axis=0))
        z = gap / np.maximum(sd, 1e-9)
        for j in np.flatnonzero((z > z_max) & (gap > min_units)):
            if j != I_ACCEL:
                out.append((i, int(j), float(z[j])))
    return out
