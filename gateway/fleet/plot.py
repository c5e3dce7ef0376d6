"""PNG of the fleet: each unit's worst margin to a limit (per cent of the limit), worst at the top,
coloured by the forecast and labelled with the parameter and the cycles to its limit (matplotlib Agg)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

_COLOURS = {"at_limit": "crimson", "forecast": "darkorange", "beyond_horizon": "gold"}


def plot_fleet(rows, path, title: str = "Fleet: worst margin to a limit per unit") -> Path:
    shown = [r for r in rows if r.margin_fraction is not None]
    fig, ax = plt.subplots(figsize=(9.0, 1.2 + 0.35 * max(len(shown), 1)), dpi=110)
    y = list(range(len(shown)))[::-1]                     # worst (first) at the top
    vals = [100.0 * r.margin_fraction for r in shown]
    cols = [_COLOURS.get(r.forecast_status, "seagreen") for r in shown]
    ax.barh(y, vals, color=cols)
    ax.set_yticks(y, [f"{r.unit} ({r.cycles} cycles)" for r in shown], fontsize=8)
    for yi, v, r in zip(y, vals, shown):
        ax.text(max(v, 0.0), yi, f"  {r.worst_parameter}: {r.forecast_text}", va="center", fontsize=7)
    ax.axvline(0.0, color="crimson", lw=1.0, ls="--")
    ax.set_xlabel("margin to the limit, % of the limit (newest cycle)")
    ax.set_title(title, fontsize=10, loc="left")
    ax.grid(axis="x", alpha=0.3)
    if vals:
        ax.set_xlim(min(0.0, min(vals)) - 5.0, max(vals) * 1.6 + 5.0)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
