"""PNG of a unit's trends: each trended parameter per cycle, its limit, the fitted trend with its
prediction band and the forecast crossing (matplotlib Agg, as gateway.report.figures)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from gateway.trend.series import PARAMETERS, values_of  # noqa: E402


def plot_trends(runs: list[dict], forecasts: dict, config: dict, path, title: str = "") -> Path:
    keys = list(PARAMETERS)
    fig, axes = plt.subplots(len(keys), 1, figsize=(9.0, 2.3 * len(keys)), sharex=True, dpi=110)
    k = np.arange(len(runs), dtype=float)
    horizon_max = 0.0
    for ax, key in zip(axes, keys):
        p = PARAMETERS[key]
        y = np.array(values_of(runs, key))
        lim = p.limit(config)
        ax.plot(k, y, "o", ms=3, label="per cycle")
        ax.axhline(lim, color="crimson", lw=1.2, ls="--", label=f"limit {lim:g} {p.unit}")
        c = forecasts.get(key)
        if c is not None and c.fit is not None:
            end = c.fit.k_last + (c.hi if c.hi is not None else (c.median or 0.0) * 1.5 if c.median else 10.0)
            end = max(end, c.fit.k_last + 5.0)
            kk = np.linspace(0.0, end, 200)
            lo, hi = c.fit.bounds(kk, c.level)
            ax.plot(kk, c.fit.mean(kk), color="k", lw=1.0, label="trend")
            ax.fill_between(kk, lo, hi, color="grey", alpha=0.25, label=f"{c.level:.0%} prediction")
            horizon_max = max(horizon_max, end)
            if c.status == "forecast":
                kc = c.fit.k_last + c.median
                ax.axvline(kc, color="crimson", lw=0.8)
                ax.axvspan(c.fit.k_last + c.lo, c.fit.k_last + (c.hi if c.hi is not None else end),
                           color="crimson", alpha=0.08)
        ax.set_ylabel(p.unit)
        ax.set_title(f"{p.label}: {c.text() if c is not None else ''}", fontsize=9, loc="left")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    axes[-1].set_xlabel("cycle")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
