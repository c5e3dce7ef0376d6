"""Identify the model's coefficients from HEALTHY measurement vectors by least squares.

Each schedule of model.py is linear in its coefficients c, and each physical state is a
first-order lag of its schedule: x' = s + (x - s) exp(-dt / tau). For every tau of a grid
the lag is undone on the smoothed measurement (z = x_s + tau dx_s/dt estimates s), c is
the ordinary least-squares solution of A c = z over all healthy samples (start, steps,
load and bleed changes included), and the tau kept is the one whose lag, driven by
A c, reproduces the raw measurement best::

    W            = w0 + w1 FuelCommand                          A = [1, cmd]
    T            = e0 + et T_in + e1 q + eb B + el L            A = [1, T_in, q, B, L], q = W theta_in/(Nr pr)
    P            = p0 + p1 Nr + p2 Nr^2                         A = [1, Nr, Nr^2]
    V            = v0 + v2 Nr^2                                 A = [1, Nr^2]

(Nr, q from the smoothed speed and fuel flow; W and T on the steady modes only, where the
faults are looked for; P and V over the whole speed range.) The healthy start curve is the median over
runs of the smoothed speed at 1 s steps of the time since the start began; tau_n is then
grid-searched on the speed's lag behind that curve and behind the set point. Only
measurement vectors go in: no simulator internals (in the field, recorded healthy cycles
of the unit or the fleet do the same job).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from gateway.estimation.model import P_STD, U_BLEED, U_CMD, U_LOAD, U_MODE, U_PAMB, U_TIN, ModelParams
from gateway.records import MeasurementVector

STEADY_MODES = (3.0, 4.0, 5.0)   # RUN, LOAD, COOLDOWN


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


def _smooth(a: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average over n samples, ignoring NaN."""
    ok = np.isfinite(a)
    v = np.where(ok, a, 0.0)
    k = np.ones(n)
    num = np.convolve(v, k, mode="same")
    den = np.convolve(ok.astype(float), k, mode="same")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan)


def _lag_sim(t: np.ndarray, target: np.ndarray, x0: float, tau: float) -> np.ndarray:
    out = np.empty_like(target)
    x = x0
    out[0] = x
    e = np.exp(-np.diff(t, prepend=t[0]) / tau)
    for k in range(1, len(t)):
        s = target[k - 1]
        x = s + (x - s) * e[k]
        out[k] = x
    return out


class _Run:
    """One healthy run as arrays: t, y (NaN = invalid), u (held), smoothed channels."""

    def __init__(self, run: list[MeasurementVector], n_ref: float, nr_min: float, smooth_n: int = 15):
        self.t, self.y, self.u, _ = _arrays(run)
        self.ys = np.column_stack([_smooth(self.y[:, j], smooth_n) for j in range(5)])
        self.nr = np.maximum(self.ys[:, 0] / n_ref, nr_min)
        self.pr = self.u[:, U_PAMB] / P_STD * 288.15 / self.u[:, U_TIN]   # q = W theta_in / (Nr pr)
        mode = self.u[:, U_MODE]
        starting = np.isin(mode, (1.0, 2.0))
        self.tau_start = np.full(len(self.t), -1.0)
        t_start = None
        for k in range(len(self.t)):
            if starting[k]:
                t_start = self.t[k] if t_start is None else t_start
                self.tau_start[k] = self.t[k] - t_start
            else:
                t_start = None
        self.running = mode > 0
        self.steady = np.isin(mode, STEADY_MODES)


def _features(r: _Run, channel: int) -> np.ndarray:
    one = np.ones(len(r.t))
    if channel == 3:
        return np.column_stack([one, r.u[:, U_CMD]])
    if channel == 1:
        q = r.ys[:, 3] / (r.nr * r.pr)
        return np.column_stack([one, r.u[:, U_TIN], q, r.u[:, U_BLEED], r.u[:, U_LOAD]])
    if channel == 2:
        return np.column_stack([one, r.nr, r.nr ** 2])
    return np.column_stack([one, r.nr ** 2])


def fit_lagged(runs: list[_Run], channel: int, grid: np.ndarray, steady_only: bool = False) -> tuple[np.ndarray, float]:
    """(coefficients, tau) of one channel: least squares on the de-lagged measurement per tau,
    tau chosen by the error of the lag it implies against the raw measurement."""
    best = (np.inf, None, None)
    for tau in grid:
        A_all, z_all = [], []
        for r in runs:
            xs = r.ys[:, channel]
            z = xs + tau * np.gradient(xs, r.t)
            A = _features(r, channel)
            ok = np.all(np.isfinite(A), axis=1) & np.isfinite(z) & (r.steady if steady_only else r.running)
            A_all.append(A[ok])
            z_all.append(z[ok])
        A, z = np.vstack(A_all), np.concatenate(z_all)
        c = np.linalg.lstsq(A, z, rcond=None)[0]
        err, n = 0.0, 0
        for r in runs:
            target = np.nan_to_num(_features(r, channel) @ c, nan=0.0)
            meas = r.y[:, channel]
            x0 = meas[np.flatnonzero(np.isfinite(meas))[0]]
            sim = _lag_sim(r.t, target, x0, tau)
            ok = np.isfinite(meas) & (r.steady if steady_only else r.running)
            err += float(np.sum((meas[ok] - sim[ok]) ** 2))
            n += int(ok.sum())
        if err / n < best[0]:
            best = (err / n, c, tau)
    return best[1], float(best[2])


def start_curve(runs: list[_Run], step_s: float = 1.0) -> np.ndarray:
    """Median over runs of the smoothed speed at tau = 0, 1, 2, ... s after the start began,
    as long as at least half the runs are still starting."""
    curve = []
    k = 0
    while True:
        vals = []
        for r in runs:
            i = np.flatnonzero((r.tau_start >= k * step_s) & (r.tau_start < (k + 1) * step_s))
            if i.size:
                vals.append(np.nanmedian(r.ys[i[:3], 0]))
        if len(vals) < max(1, len(runs) // 2):
            break
        curve.append(float(np.median(vals)))
        k += 1
    return np.array(curve)


def fit_tau_n(runs: list[_Run], curve: np.ndarray, n_grid: np.ndarray) -> float:
    params = ModelParams(start_curve=tuple(curve))
    from gateway.estimation.model import ApuModel
    model = ApuModel(params)
    best = (np.inf, None)
    for tau in n_grid:
        err = 0.0
        for r in runs:
            u9 = np.column_stack([r.u, r.tau_start])
            target = np.array([model.speed_target(u)[0] for u in u9])
            meas = r.y[:, 0]
            sim = _lag_sim(r.t, target, float(np.nan_to_num(meas[0])), tau)
            ok = np.isfinite(meas) & r.running
            err += float(np.sum((meas[ok] - sim[ok]) ** 2))
        if err < best[0]:
            best = (err, tau)
    return float(best[1])


def fit_spool_down(runs: list[_Run]) -> tuple[float, float]:
    """(c, d) of dN/dt = -(c N^2 + d N) by least squares on the smoothed speed while unfuelled."""
    A_all, b_all = [], []
    for r in runs:
        sel = np.isin(r.u[:, U_MODE], (0.0, 6.0)) & (r.ys[:, 0] > 2000.0)
        dn = np.gradient(r.ys[:, 0], r.t)
        ok = sel & np.isfinite(dn)
        n = r.ys[ok, 0]
        A_all.append(np.column_stack([n * n, n]))
        b_all.append(-dn[ok])
    A, b = np.vstack(A_all), np.concatenate(b_all)
    if len(b) < 10:
        return 6.6e-6, 0.0066
    c, d = np.linalg.lstsq(A, b, rcond=None)[0]
    return float(max(c, SPOOL_C_MIN)), float(max(d, SPOOL_D_MIN))


GRID = np.geomspace(0.05, 8.0, 20)     # the time constants' search grid [s]
SPOOL_C_MIN, SPOOL_D_MIN = 1e-9, 1e-4  # fit_spool_down's floors


def rated_speed(runs: list[list[MeasurementVector]], default: float) -> float:
    """n_ref: the median speed set point in RUN and LOAD (the governed 100 % speed) [rpm]."""
    sp = [m.u[1] for r in runs for m in r if m.u[U_MODE] in (3.0, 4.0) and m.u_valid[1] and m.u[1] > 0]
    return float(np.median(sp)) if sp else float(default)


def at_bounds(params: ModelParams, grid: np.ndarray = GRID) -> list[str]:
    """The coefficients that the fit left at a bound of its search (a sign that the model and the
    data disagree there: the coefficient then describes the bound, not the unit)."""
    notes = []
    for k in ("tau_n", "tau_t", "tau_p", "tau_w", "tau_v"):
        v = getattr(params, k)
        if v <= grid[0] * (1 + 1e-9) or v >= grid[-1] * (1 - 1e-9):
            notes.append(f"{k} = {v:.4g} s is at the bound of its search [{grid[0]:g}, {grid[-1]:g}] s")
    if params.spool_c <= SPOOL_C_MIN * (1 + 1e-9):
        notes.append(f"spool_c = {params.spool_c:.3g} is at its floor {SPOOL_C_MIN:g} (no quadratic drag seen)")
    if params.spool_d <= SPOOL_D_MIN * (1 + 1e-9):
        notes.append(f"spool_d = {params.spool_d:.3g} is at its floor {SPOOL_D_MIN:g}")
    return notes


def calibrate(runs: list[list[MeasurementVector]], base: ModelParams | None = None,
              grid: np.ndarray | None = None) -> ModelParams:
    """All coefficients of the model from healthy runs (see the module docstring)."""
    base = base or ModelParams()
    grid = GRID if grid is None else grid
    base = replace(base, n_ref=rated_speed(runs, base.n_ref))
    rs = [_Run(r, base.n_ref, base.nr_min) for r in runs]
    # fuel and EGT: fitted where the faults are looked for (steady modes); the pump and the
    # vibration need the whole speed range, so the start is in their fit
    (w0, w1), tau_w = fit_lagged(rs, 3, grid, steady_only=True)
    (e0, et, e1, eb, el), tau_t = fit_lagged(rs, 1, grid, steady_only=True)
    (p0, p1, p2), tau_p = fit_lagged(rs, 2, grid)
    (v0, v2), tau_v = fit_lagged(rs, 4, grid)
    curve = start_curve(rs)
    spool_c, spool_d = fit_spool_down(rs)
    tau_n = fit_tau_n(rs, curve, grid)
    kw = dict(w0=w0, w1=w1, e0=e0, et=et, e1=e1, eb=eb, el=el, p0=p0, p1=p1, p2=p2, v0=v0, v2=v2,
              tau_w=tau_w, tau_t=tau_t, tau_p=tau_p, tau_v=tau_v, tau_n=tau_n, spool_c=spool_c, spool_d=spool_d)
    return replace(base, start_curve=tuple(round(float(c), 1) for c in curve),
                   **{k: float(v) for k, v in kw.items()})


def noise_sigmas(runs: list[list[MeasurementVector]]) -> np.ndarray:
    """Robust per-channel noise sigma from first differences in steady segments (MAD / sqrt 2)."""
    d = []
    for run in runs:
        t, y, u, _ = _arrays(run)
        steady = np.isin(u[:, U_MODE], STEADY_MODES)
        d.append(np.diff(y, axis=0)[steady[1:] & steady[:-1]])
    dy = np.vstack(d)
    med = np.nanmedian(dy, axis=0)
    return 1.4826 * np.nanmedian(np.abs(dy - med), axis=0) / math.sqrt(2.0)


# -- the driver: recorded healthy logs -> [model] table ---------------------------------------------

MODEL_KEYS = ("n_ref", "tau_n", "tau_t", "tau_p", "tau_w", "tau_v", "w0", "w1", "e0", "et", "e1", "eb", "el",
              "p0", "p1", "p2", "v0", "v2", "start_curve", "spool_c", "spool_d")


def vectors_from_log(path, config: dict | None = None, problems: list | None = None) -> list[list[MeasurementVector]]:
    """The measurement vectors of one recorded log, as the live gateway assembles them: frames
    (gateway.recording.logfiles.read_frames, any supported format) through gateway.pipeline.Pipeline
    (DBC decode, E2E checks, assembly). One run per time base: a confirmed jump of the frame time
    (logs concatenated, the ECU restarted) starts a new run."""
    from gateway.config import load_config
    from gateway.contract import load_database
    from gateway.pipeline import CollectingSink, Pipeline
    from gateway.recording.logfiles import read_frames

    cfg = config if config is not None else load_config()
    pipe = Pipeline(load_database(), cfg, CollectingSink(keep_frames=False, topics=set()),
                    listen_only=True, ts_source="recorded")
    max_gap = float(cfg["assembly"]["max_gap_s"])
    runs: list[list[MeasurementVector]] = [[]]

    def collect(m, _step):
        run = runs[-1]
        if run and (m.t < run[-1].t or m.t - run[-1].t > max_gap):
            runs.append([])
        runs[-1].append(m)

    pipe.observers.append(collect)
    for msg in read_frames(path, problems):
        pipe.on_frame(msg)
    pipe.finish()
    return [r for r in runs if r]


def calibrate_logs(paths, config: dict | None = None, min_steady_s: float = 20.0
                   ) -> tuple[ModelParams, np.ndarray, list[list[MeasurementVector]]]:
    """(model parameters, per-channel noise sigma, the runs) fitted on recorded HEALTHY logs.

    Raises UsageError naming the file when a log gives no measurement vector, and when the logs
    together hold less than min_steady_s of steady running (RUN/LOAD/COOLDOWN) or no start."""
    from gateway.config import load_config
    from gateway.errors import UsageError

    cfg = config if config is not None else load_config()
    runs: list[list[MeasurementVector]] = []
    for p in paths:
        got = vectors_from_log(p, cfg)
        if not got:
            raise UsageError(f"{p}: no measurement vector could be assembled (no APU ECU frames of "
                             f"dbc/apu.dbc in it?); give recorded healthy cycles of the APU")
        runs.extend(got)
    steady = sum(float(np.sum(np.isin([m.u[U_MODE] for m in r], STEADY_MODES))) for r in runs)
    step_s = float(cfg["assembly"]["step_s"])
    if steady * step_s < min_steady_s:
        raise UsageError(f"{', '.join(map(str, paths))}: only {steady * step_s:.1f} s of steady running "
                         f"(RUN/LOAD/COOLDOWN); calibration needs at least {min_steady_s:.0f} s of healthy cycles")
    if not any(np.isin([m.u[U_MODE] for m in r], (1.0, 2.0)).any() for r in runs):
        raise UsageError(f"{', '.join(map(str, paths))}: no start (mode START/ACCEL) in the logs; the start "
                         f"curve needs at least one recorded start")
    base = ModelParams.from_config(cfg["model"])
    return calibrate(runs, base), noise_sigmas(runs), runs


def clip_to_ranges(values: dict, model_cfg: dict) -> tuple[dict, list[str]]:
    out, notes = {}, []
    for k, v in values.items():
        rng = model_cfg.get(f"{k}_range")
        if rng is not None:
            lo, hi = rng
            if isinstance(v, tuple):
                v2 = tuple(min(max(a, lo), hi) for a in v)
            else:
                v2 = min(max(v, lo), hi)
            if v2 != v:
                notes.append(f"{k} clipped to its range [{lo}, {hi}]")
            v = v2
        out[k] = v
    return out, notes


def model_toml(params: ModelParams, sigma: np.ndarray, sources, model_cfg: dict) -> str:
    """The [model] table (a config file for --config / load_config), with where it came from."""
    values, notes = clip_to_ranges({k: getattr(params, k) for k in MODEL_KEYS}, model_cfg)
    lines = ["# apu-gateway model calibrated by `python -m gateway.estimation.calibrate` from healthy logs:"]
    lines += [f"#   {s}" for s in sources]
    lines.append("# Measured noise sigma per channel (rotor_speed rpm, egt K, oil_pressure kPa, fuel_flow kg/h,")
    lines.append("# vibration mm/s), for comparison with [ekf] r_sigma: "
                 + ", ".join(f"{s:.4g}" for s in np.asarray(sigma, float)))
    lines += [f"# note: {n}" for n in notes]
    lines.append("[model]")
    for k, v in values.items():
        if isinstance(v, tuple):
            lines.append(f"{k} = [{', '.join(repr(float(a)) for a in v)}]")
        else:
            lines.append(f"{k} = {float(v)!r}")
    return "\n".join(lines) + "\n"


def model_only_main(argv: list[str] | None = None) -> int:
    """The model-and-trend fit alone (no reference, no held-out check): LOG... [-o model.toml] [--config FILE].
    `python -m gateway.estimation.calibrate` is `apugw calibrate` (the whole type file)."""
    import argparse
    import sys

    from gateway.config import load_config
    from gateway.errors import UsageError

    ap = argparse.ArgumentParser(
        prog="gateway.estimation.calibrate.model_only_main",
        description="Fit the gateway's APU model ([model] coefficients, start curve, time constants) from "
                    "recorded HEALTHY cycles (.mcap .log .asc .blf .trc .csv), decoded through the gateway's "
                    "own pipeline. Writes a TOML file to pass as --config (or prints it).")
    ap.add_argument("logs", nargs="+", help="recorded healthy logs of the APU (each with at least one start)")
    ap.add_argument("-o", "--output", help="write the [model] table here (default: print it)")
    ap.add_argument("--config", help="configuration TOML to start from (assembly step, model n_ref ...)")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config)
        params, sigma, runs = calibrate_logs(args.logs, cfg)
        text = model_toml(params, sigma, [str(p) for p in args.logs], cfg["model"])
        load_config(None, {"model": _parse_model(text)})       # the output must load as a config
        from gateway.trend.calibration import calibrate_trend_logs
        trend = calibrate_trend_logs(args.logs, load_config(args.config, {"model": _parse_model(text)}))
        text += trend.toml()
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print("\n".join(trend.report()), file=sys.stderr)
    if args.output:
        with open(args.output, "w", encoding="utf-8") as fh:
            fh.write(text)
        print(f"{args.output}: [model] from {len(runs)} runs, {sum(len(r) for r in runs)} measurement vectors",
              file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


def _parse_model(text: str) -> dict:
    import tomllib
    return tomllib.loads(text)["model"]


if __name__ == "__main__":
    # an alias of `apugw calibrate`: the type file the diagnosis needs (model, noise, reference, spreads, trend)
    import sys

    from gateway.cli import main as apugw_main
    raise SystemExit(apugw_main(["calibrate", *sys.argv[1:]]))
