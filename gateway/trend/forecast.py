"""Cycles-to-limit forecasts from a unit's trend series, and the prognostics metrics they are scored by.

Trend model (per trended parameter y over cycle number k, weights w_i = forgetting^(k_n - k_i))::

    linear:       y_i = b0 + b1 k_i + e_i,                 e_i ~ N(0, s^2 / w_i)
    exponential:  log|y_i - y_ref| = b0 + b1 k_i + e_i      (y_ref = the first records' level minus a
                  small offset in the direction of the trend; degradation that accelerates)

fitted by weighted least squares: b = (X^T W X)^-1 X^T W y, Cov(b) = s^2 (X^T W X)^-1 with
s^2 = sum w_i r_i^2 / (n - 2). The prediction at a future cycle k has the Student-t predictive
distribution  y(k) ~ b0 + b1 k +- t_(n-2) sqrt(x^T Cov(b) x + s^2)  (x = [1, k]), i.e. the interval
covers a future record's value, scatter included.

Cycles to limit L from the newest cycle k_n: the median is where the fitted mean crosses L; the
interval ends are where the upper and lower prediction bounds cross L (the bound nearer the limit
crosses first: the early end). A forecast is only made when the slope points toward the limit and is
significant: `significance` is given in normal standard errors (3: a one-sided tail of
P = 1 - Phi(3) = 0.00135), and since se(b1) is itself estimated from the n - 2 residuals, b1 / se(b1)
is Student-t with n - 2 degrees of freedom, so the slope counts when::

    |b1| / se(b1) >= t_(n-2)^-1(Phi(significance))     (19 at 2 dof, 5.5 at 5, 3.3 at 30, 3.0 at 1000)

otherwise the unit has "no significant trend" (a healthy unit's scatter must not produce a "N cycles
left"; at few records a chance slope 3 se from zero is far likelier than 3 normal sigmas). A crossing
beyond `horizon` cycles is reported as beyond.

Metrics (Saxena et al., "Metrics for offline evaluation of prognostic performance", IJPHM 2010; the
NASA Prognostics Center of Excellence definitions):

- alpha-lambda: at time t_lambda = t_s + lambda (t_EOL - t_s), the prediction r_hat is correct when
  (1 - alpha) r* <= r_hat <= (1 + alpha) r*,  r* the true remaining life (alpha = 0.2 here).
- prognostic horizon: PH = t_EOL - t_i, t_i the first prediction time from which on every prediction
  stays within r* +- alpha t_EOL (alpha-bounds around the truth, width proportional to the end of life).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from statistics import NormalDist

import numpy as np


@dataclass
class TrendFit:
    """A WLS line through (cycle, value) or, exponential, through (cycle, log distance)."""

    model: str
    coef: np.ndarray            # [b0, b1]
    cov: np.ndarray             # Cov(b)
    s2: float                   # residual variance at weight 1
    dof: int
    n: int
    k_last: float
    y_ref: float = 0.0          # exponential: y = y_ref + sign * exp(b0 + b1 k)
    sign: float = 1.0

    def mean(self, k) -> np.ndarray:
        k = np.asarray(k, float)
        lin = self.coef[0] + self.coef[1] * k
        if self.model == "exponential":
            return self.y_ref + self.sign * np.exp(lin)
        return lin

    def bounds(self, k, level: float) -> tuple[np.ndarray, np.ndarray]:
        """Prediction interval (lo, hi) of a new record's value at cycle(s) k."""
        k = np.asarray(k, float)
        from scipy import stats as _stats  # imported on first use: scipy.stats costs ~1 s to import
        q = float(_stats.t.ppf(0.5 + level / 2.0, max(self.dof, 1)))
        var = self.cov[0, 0] + 2.0 * k * self.cov[0, 1] + k * k * self.cov[1, 1] + self.s2
        lin = self.coef[0] + self.coef[1] * k
        a, b = lin - q * np.sqrt(var), lin + q * np.sqrt(var)
        if self.model == "exponential":
            a, b = self.y_ref + self.sign * np.exp(a), self.y_ref + self.sign * np.exp(b)
        return np.minimum(a, b), np.maximum(a, b)

    @property
    def slope_t(self) -> float:
        """b1 / se(b1) (in the fitted space)."""
        se = math.sqrt(max(self.cov[1, 1], 1e-300))
        return float(self.coef[1] / se)


def fit_trend(cycles, values, model: str = "linear", forgetting: float = 1.0,
              direction: str | None = None) -> TrendFit | None:
    """WLS fit of the trend (None with fewer than 3 finite points). direction ("min": the parameter
    falls toward a lower limit, "max": rises to an upper one) sets the exponential model's sign."""
    k = np.asarray(cycles, float)
    y = np.asarray(values, float)
    ok = np.isfinite(k) & np.isfinite(y)
    k, y = k[ok], y[ok]
    n = k.size
    if n < 3:
        return None
    w = forgetting ** (k.max() - k)
    y_ref, sign = 0.0, 1.0
    if model == "exponential":
        sign = -1.0 if direction == "min" else 1.0
        head = y[: max(3, n // 5)]
        spread = float(np.std(y)) if n > 1 else 1.0
        # the reference sits just before the first level, on the side away from the trend
        y_ref = float(np.median(head)) - sign * max(spread, 1e-9)
        d = sign * (y - y_ref)
        d = np.maximum(d, 1e-9 * max(spread, 1e-9))
        yy = np.log(d)
    elif model == "linear":
        yy = y
    else:
        from gateway.errors import UsageError
        raise UsageError(f"trend.forecast.model = {model!r}: use linear or exponential")
    X = np.column_stack([np.ones(n), k])
    XtW = X.T * w
    A = XtW @ X
    try:
        Ainv = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        return None
    b = Ainv @ (XtW @ yy)
    r = yy - X @ b
    dof = n - 2
    s2 = float(np.sum(w * r * r) / max(dof, 1))
    if not np.isfinite(s2) or s2 <= 0:
        s2 = 1e-12
    return TrendFit(model, b, Ainv * s2, s2, dof, n, float(k.max()), y_ref, sign)


@dataclass
class CyclesToLimit:
    """Forecast cycles from the newest record until the parameter reaches its limit."""

    parameter: str
    limit: float
    direction: str                  # "min" (falls to a lower limit) or "max"
    status: str                     # "forecast", "no_trend", "beyond_horizon", "at_limit", "too_few"
    median: float | None = None     # cycles from the newest record
    lo: float | None = None
    hi: float | None = None         # None: not within the horizon
    level: float = 0.9
    slope_per_cycle: float | None = None
    slope_t: float | None = None
    n: int = 0
    fit: TrendFit | None = field(default=None, repr=False)

    def text(self) -> str:
        if self.status == "forecast":
            hi = f"{self.hi:.0f}" if self.hi is not None else f">{self.horizon_text}"
            return f"{self.median:.0f} cycles ({self.lo:.0f}-{hi}, {self.level:.0%})"
        return {"no_trend": "no significant trend", "beyond_horizon": "beyond the horizon",
                "at_limit": "at or past the limit", "too_few": "too few records"}[self.status]

    horizon_text: str = ""


def slope_threshold(significance: float, dof: int) -> float:
    """The |b1| / se(b1) a slope must reach: the Student-t (dof) quantile of the same one-sided tail as
    `significance` normal standard errors (see the module docstring)."""
    from scipy import stats as _stats  # imported on first use: scipy.stats costs ~1 s to import
    return float(_stats.t.ppf(NormalDist().cdf(float(significance)), max(int(dof), 1)))


def _first_crossing(f, k0: float, horizon: float, limit: float, direction: str) -> float | None:
    """Smallest dk in (0, horizon] where f(k0 + dk) reaches the limit (grid then bisection), or None."""
    grid = np.linspace(0.0, horizon, int(min(4000, max(50, horizon * 4))) + 1)
    v = f(k0 + grid)
    hit = (v <= limit) if direction == "min" else (v >= limit)
    if not hit.any():
        return None
    i = int(np.argmax(hit))
    if i == 0:
        return 0.0
    a, b = grid[i - 1], grid[i]
    for _ in range(40):
        m = 0.5 * (a + b)
        vm = f(np.array([k0 + m]))[0]
        if (vm <= limit) if direction == "min" else (vm >= limit):
            b = m
        else:
            a = m
    return float(b)


def cycles_to_limit(parameter: str, cycles, values, limit: float, direction: str, *, horizon: float = 200.0,
                    level: float = 0.9, significance: float = 3.0, model: str = "linear",
                    forgetting: float = 1.0, min_records: int = 6) -> CyclesToLimit:
    """Cycles from the newest record until `parameter` reaches `limit` (see the module docstring)."""
    k = np.asarray(cycles, float)
    y = np.asarray(values, float)
    ok = np.isfinite(k) & np.isfinite(y)
    out = CyclesToLimit(parameter, float(limit), direction, "too_few", level=level, n=int(ok.sum()),
                        horizon_text=f"{horizon:.0f}")
    if ok.sum() < max(3, min_records):
        return out
    fit = fit_trend(k[ok], y[ok], model, forgetting, direction)
    if fit is None:
        return out
    out.fit = fit
    k0 = fit.k_last
    toward = -1.0 if direction == "min" else 1.0
    out.slope_t = fit.slope_t
    # slope in value units per cycle at the newest record
    out.slope_per_cycle = float((fit.mean(k0 + 0.5) - fit.mean(k0 - 0.5)))
    now = float(fit.mean(k0))
    if (now <= limit) if direction == "min" else (now >= limit):
        out.status, out.median, out.lo, out.hi = "at_limit", 0.0, 0.0, 0.0
        return out
    if toward * fit.coef[1] * (fit.sign if model == "exponential" else 1.0) <= 0 or \
            abs(fit.slope_t) < slope_threshold(significance, fit.dof):
        out.status = "no_trend"
        return out
    med = _first_crossing(fit.mean, k0, horizon, limit, direction)
    # early end: the bound nearer the limit (lower bound for a lower limit)
    lo_b = _first_crossing(lambda kk: fit.bounds(kk, level)[0 if direction == "min" else 1], k0, horizon, limit,
                           direction)
    hi_b = _first_crossing(lambda kk: fit.bounds(kk, level)[1 if direction == "min" else 0], k0, horizon, limit,
                           direction)
    if med is None:
        out.status = "beyond_horizon"
        out.lo = lo_b
        return out
    out.status, out.median, out.lo, out.hi = "forecast", med, (lo_b if lo_b is not None else 0.0), hi_b
    return out


# -- metrics ------------------------------------------------------------------------------------
def alpha_lambda(true_rul: float, predicted_rul: float | None, alpha: float = 0.2) -> bool:
    """alpha-lambda: (1 - alpha) r* <= r_hat <= (1 + alpha) r* (a missing prediction is wrong)."""
    if predicted_rul is None or not math.isfinite(predicted_rul):
        return False
    return (1.0 - alpha) * true_rul <= predicted_rul <= (1.0 + alpha) * true_rul


def alpha_lambda_accuracy(cases, alpha: float = 0.2) -> float:
    """Fraction of (true_rul, predicted_rul) pairs, each made at the same lambda, inside the alpha cone."""
    cases = list(cases)
    if not cases:
        return float("nan")
    return sum(alpha_lambda(t, p, alpha) for t, p in cases) / len(cases)


def prognostic_horizon(times, true_ruls, predicted_ruls, eol: float, alpha: float = 0.2,
                       t_start: float = 0.0) -> float:
    """PH = t_EOL - t_i, t_i the first time from which every prediction is within r* +- alpha (t_EOL - t_s)
    (0 when even the last prediction is outside; times in cycles or seconds alike)."""
    t = np.asarray(times, float)
    r = np.asarray(true_ruls, float)
    p = np.array([np.nan if v is None else v for v in predicted_ruls], float)
    band = alpha * (eol - t_start)
    inside = np.isfinite(p) & (np.abs(p - r) <= band)
    if not inside.size or not inside[-1]:
        return 0.0
    j = inside.size - 1
    while j > 0 and inside[j - 1]:
        j -= 1
    return float(eol - t[j])


def naive_cycles_to_limit(values, limit: float, direction: str, window: int = 2) -> float | None:
    """Baseline: the slope of the last `window` records extrapolated to the limit (None when flat/away)."""
    y = np.asarray([v for v in values if v is not None and math.isfinite(v)], float)
    if y.size < window:
        return None
    slope = (y[-1] - y[-window]) / (window - 1)
    gap = limit - y[-1]
    if slope == 0 or gap / slope < 0:
        return None if gap * (-1 if direction == "min" else 1) > 0 else 0.0
    return float(gap / slope)
