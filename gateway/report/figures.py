"""PNG figures of a gateway run, from plain data (the topic dicts of the MCAP layout).

Every function takes lists of the JSON objects of one or more topics (as
:func:`gateway.recording.reader.iter_json` yields them), writes one PNG and returns
its path. Time on the x axis is ``t - t0`` in seconds; ``t0`` defaults to the first
measurement's time so a log recorded with wall-clock timestamps still starts at 0.
Values that are null (not valid, skipped) are left out of a line, never drawn as 0.

matplotlib runs on the Agg backend (no display needed); each figure is closed after
saving, so a long evaluation does not accumulate them.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
import numpy as np  # noqa: E402

from gateway.contract import HYPOTHESES, MEASURED  # noqa: E402

UNITS: dict[str, str] = {m[0]: m[3] for m in MEASURED}
LABELS: dict[str, str] = {
    "rotor_speed": "Rotor speed N",
    "egt": "Exhaust gas temperature",
    "oil_pressure": "Oil pressure",
    "fuel_flow": "Fuel flow",
    "vibration": "Vibration",
}
DPI = 110
SIZE = (9.0, 4.5)


def _num(x) -> float:
    """x as float; None/NaN/non-numbers -> NaN (left out of lines)."""
    if x is None or isinstance(x, bool):
        return math.nan
    try:
        v = float(x)
    except (TypeError, ValueError):
        return math.nan
    return v if math.isfinite(v) else math.nan


def series(records: Iterable[Mapping], *keys: str) -> tuple[np.ndarray, np.ndarray]:
    """(t, value) arrays of records[...][keys...], the records where the value is a finite number."""
    t, v = [], []
    isfinite = math.isfinite
    for r in records:
        x = r
        for k in keys:
            x = x.get(k) if type(x) is dict or isinstance(x, Mapping) else None
        tt = r.get("t")
        if type(x) is not float or type(tt) is not float:  # the slow path only for ints, None, strings
            x, tt = _num(x), _num(tt)
        if not (isfinite(x) and isfinite(tt)):
            continue
        t.append(tt)
        v.append(x)
    return np.asarray(t, float), np.asarray(v, float)


def first_time(*topics: Iterable[Mapping] | None) -> float:
    """The earliest "t" over the given record lists (0.0 when there is none)."""
    ts = [_num(r.get("t")) for recs in topics if recs for r in recs[:1]]
    ts = [t for t in ts if not math.isnan(t)]
    return min(ts) if ts else 0.0


def _label(name: str) -> str:
    unit = UNITS.get(name)
    return f"{LABELS.get(name, name)} ({unit})" if unit else LABELS.get(name, name)


def _save(fig, path: str | os.PathLike) -> str:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(p, dpi=DPI, format="png")
    plt.close(fig)
    return str(p)


def _draw_parameter(ax, name: str, measurements, estimates, truth, t0: float, point_limit: int = 20000) -> None:
    tm, ym = series(measurements, name)
    if len(tm) > point_limit:  # a long log: thin the raw points (the estimate line keeps every step)
        step = int(math.ceil(len(tm) / point_limit))
        tm, ym = tm[::step], ym[::step]
    ax.plot(tm - t0, ym, ".", ms=1.5, color="0.55", alpha=0.6, label="measured", rasterized=True)
    te, xe = series(estimates, "state", name)
    ts, sd = series(estimates, "std", name)
    if len(te):
        ax.plot(te - t0, xe, "-", lw=1.2, color="tab:blue", label="EKF estimate")
        if len(ts) == len(te) and np.allclose(ts, te):
            ax.fill_between(te - t0, xe - 2 * sd, xe + 2 * sd, color="tab:blue", alpha=0.2, lw=0,
                            label="estimate ± 2σ")
    if truth:
        tt, xt = series(truth, name)
        if len(tt):
            ax.plot(tt - t0, xt, "--", lw=1.0, color="tab:red", label="true")
    ax.set_ylabel(_label(name))
    ax.grid(True, alpha=0.3)


def plot_parameter(name: str, measurements: Sequence[Mapping], estimates: Sequence[Mapping],
                   truth: Sequence[Mapping] | None, path: str | os.PathLike, t0: float | None = None) -> str:
    """One measured parameter: raw measurements (points), EKF estimate x_hat (line) with the band
    x_hat ± 2 sqrt(P_ii), and the simulator's truth (dashed) when given."""
    t0 = first_time(measurements, estimates) if t0 is None else t0
    fig, ax = plt.subplots(figsize=SIZE)
    _draw_parameter(ax, name, measurements, estimates, truth, t0)
    ax.set_xlabel("time (s)")
    ax.set_title(f"{LABELS.get(name, name)}: measured, EKF estimate" + (", true" if truth else ""))
    ax.legend(loc="best", fontsize=8, markerscale=6)
    return _save(fig, path)


def start_window(measurements: Sequence[Mapping], t0: float, settle_s: float = 10.0,
                 default_s: float = 60.0) -> float:
    """End of the start (absolute time): the first RUN/LOAD mode sample (mode >= 3) after a START
    or ACCEL one, plus settle_s; t0 + default_s when the log shows no start."""
    started = False
    for r in measurements:
        mode = _num(r.get("mode"))
        if math.isnan(mode):
            continue
        if mode in (1.0, 2.0):
            started = True
        elif started and mode >= 3.0:
            return float(r["t"]) + settle_s
    return t0 + default_s


def plot_start(measurements: Sequence[Mapping], estimates: Sequence[Mapping], truth: Sequence[Mapping] | None,
               path: str | os.PathLike, t0: float | None = None, t_end: float | None = None) -> str:
    """The paper's Figure 1: rotor speed measured / EKF-estimated / true over a start.

    The window runs from t0 to t_end (absolute; default: the start's end by the mode signal, see
    :func:`start_window`)."""
    t0 = first_time(measurements, estimates) if t0 is None else t0
    t_end = start_window(measurements, t0) if t_end is None else t_end

    def cut(recs):
        return [r for r in recs or () if t0 <= _num(r.get("t")) <= t_end]

    fig, ax = plt.subplots(figsize=SIZE)
    _draw_parameter(ax, "rotor_speed", cut(measurements), cut(estimates), cut(truth) if truth else None, t0)
    ax.set_xlabel("time since start (s)")
    ax.set_title("Rotor speed over a start: measured, EKF estimate" + (", true" if truth else ""))
    ax.legend(loc="lower right", fontsize=8, markerscale=6)
    return _save(fig, path)


def plot_posteriors(posteriors: Sequence[Mapping], beta: float, onset_s: float | None, path: str | os.PathLike,
                    t0: float = 0.0, hypotheses: Sequence[str] | None = None) -> str:
    """The paper's Figure 2: P(F_i | r_1:k) of each hypothesis over time, the decision threshold
    beta (dashed) and the fault onset (vertical line; onset_s is absolute, in the log's clock)."""
    hyps = list(hypotheses) if hypotheses else [h for h in HYPOTHESES
                                                if any(h in (p.get("posterior") or {}) for p in posteriors[:1])]
    if not hyps:
        hyps = list(HYPOTHESES)
    fig, ax = plt.subplots(figsize=SIZE)
    cmap = plt.get_cmap("tab10")
    for i, h in enumerate(hyps):
        t, p = series(posteriors, "posterior", h)
        if len(t):
            ax.plot(t - t0, p, lw=1.6 if h != "healthy" else 1.2, color=cmap(i % 10),
                    ls="-" if h != "unknown" else ":", label=h)
    ax.axhline(beta, color="k", ls="--", lw=1.0, label=f"β = {beta:g}")
    if onset_s is not None and math.isfinite(onset_s):
        ax.axvline(onset_s - t0, color="tab:red", ls="-.", lw=1.0, label=f"fault onset {onset_s - t0:.1f} s")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("posterior probability")
    ax.set_title("Fault hypothesis posteriors P(F_i | r_1:k)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8)
    return _save(fig, path)


def chi2_bound(dof: np.ndarray, alpha: float) -> np.ndarray:
    """chi^2_{1-alpha}(dof) for each step (NaN where dof = 0)."""
    from scipy.stats import chi2

    dof = np.asarray(dof, float)
    out = np.full(dof.shape, np.nan)
    ok = dof > 0
    out[ok] = chi2.ppf(1.0 - alpha, dof[ok])
    return out


def nis_series(innovations: Sequence[Mapping]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, NIS, dof) of the steps that had an update (dof > 0 and NIS a number)."""
    t, nis, dof = [], [], []
    for r in innovations:
        v, d, tt = _num(r.get("nis")), _num(r.get("dof")), _num(r.get("t"))
        if math.isnan(v) or math.isnan(d) or math.isnan(tt) or d <= 0:
            continue
        t.append(tt)
        nis.append(v)
        dof.append(d)
    return np.asarray(t), np.asarray(nis), np.asarray(dof)


def plot_nis(innovations: Sequence[Mapping], path: str | os.PathLike, alpha: float = 0.01,
             t0: float | None = None) -> str:
    """Normalised innovation squared NIS_k = r_k^T S_k^-1 r_k with its bound chi^2_{1-alpha}(m_k),
    m_k = the number of measurements in step k's update. A consistent filter on a healthy engine
    stays under the bound in all but about alpha of the steps."""
    t, nis, dof = nis_series(innovations)
    t0 = (float(t[0]) if len(t) else 0.0) if t0 is None else t0
    bound = chi2_bound(dof, alpha)
    fig, ax = plt.subplots(figsize=SIZE)
    if len(t):
        ax.plot(t - t0, np.maximum(nis, 1e-6), lw=0.8, color="tab:blue", label="NIS")
        ax.step(t - t0, bound, where="post", color="tab:red", ls="--", lw=1.0,
                label=f"χ² bound, 1-α = {1 - alpha:g} (dof per step)")
        above = float(np.mean(nis > bound)) if len(nis) else 0.0
        ax.set_title(f"Normalised innovation squared ({100 * above:.2f} % of {len(t)} steps above the bound)")
        ax.set_yscale("log")
    else:
        ax.set_title("Normalised innovation squared (no updates in the log)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("NIS")
    ax.grid(True, alpha=0.3, which="both")
    if len(t):
        ax.legend(loc="upper right", fontsize=8)
    return _save(fig, path)


def plot_roc(curves: Mapping[str, tuple[Sequence[float], Sequence[float], float]], path: str | os.PathLike,
             title: str = "ROC over the decision threshold") -> str:
    """The paper's Figure 3: ROC curves (false positive rate, true positive rate) of the method and the
    baselines, each labelled with its AUC (trapezoidal), and the chance diagonal."""
    fig, ax = plt.subplots(figsize=(6.0, 5.5))
    for i, (name, (fpr, tpr, auc)) in enumerate(curves.items()):
        fpr, tpr = np.asarray(fpr, float), np.asarray(tpr, float)
        order = np.lexsort((tpr, fpr))
        lw = 2.0 if i == 0 else 1.2
        ax.plot(fpr[order], tpr[order], lw=lw, marker="." if len(fpr) < 30 else None,
                label=f"{name} (AUC {auc:.3f})" if auc is not None and math.isfinite(auc) else name)
    ax.plot([0, 1], [0, 1], color="0.6", ls=":", lw=1.0, label="chance")
    ax.set_xlim(-0.01, 1.01)
    ax.set_ylim(-0.01, 1.01)
    ax.set_xlabel("false positive rate (1 - specificity)")
    ax.set_ylabel("true positive rate (sensitivity)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    return _save(fig, path)


__all__ = ["plot_parameter", "plot_start", "plot_posteriors", "plot_nis", "plot_roc", "series", "first_time",
           "start_window", "chi2_bound", "nis_series"]
