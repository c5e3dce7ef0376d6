"""Prognostics figures: cycles-to-limit forecasts on simulated degradation runs, scored by NASA's metrics.

    python bench/run.py --only trend [--quick]

For each seed: a degradation run (sim.degrade, one unit, magnitude growing per cycle with scatter) is
put through the real gateway pipeline (frames -> decode -> assembly -> EKF/classifier) with the
TrendMonitor as an observer; the run records' trended parameter is forecast (gateway.trend.forecast)
after every cycle. Figures:

- prognostics_alpha_lambda_accuracy_l50 / _l75: fraction of seeds whose forecast made at half (lambda
  = 0.5) and three quarters (0.75) of the true life lies within +-20 % of the true cycles to limit
  (alpha = 0.2), beside the naive baseline (slope of the last two records extrapolated to the limit).
- prognostics_interval_coverage_l50 / _l75: fraction of those forecasts whose interval covers the truth.
- prognostics_horizon_cycles: mean prognostic horizon (alpha = 0.2 bounds around the truth, width
  alpha * end of life), beside the naive baseline's; the note has every seed's forecasts.
- prognostics_healthy_crossing_forecasts: forecasts of a limit crossing (any trended parameter, after
  every cycle) on units of the same kind without degradation: must be 0.
"""

from __future__ import annotations

import math
import os
import sys
from multiprocessing import get_context
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


from bench.figure import Figure  # noqa: E402 (after the path is set)

_CFG = None
_CFG_PATH = None
_DB = None
# worker processes for the cycles (APUGW_BENCH_JOBS=1 on a shared machine)
JOBS = int(os.environ.get("APUGW_BENCH_JOBS", "0")) or min(2, os.cpu_count() or 1)


def run_cycle(item):
    """One cycle through the gateway: (scenario, extra labels, overrides, config path) -> (run records, labels)."""
    global _CFG, _CFG_PATH, _DB
    from gateway.config import load_config
    from gateway.contract import load_database
    from gateway.pipeline import CollectingSink, Pipeline
    from sim.scenario import ScenarioRun
    sc, extra, overrides, config_path = item
    if _CFG is None or overrides or config_path != _CFG_PATH:
        _CFG = load_config(config_path, overrides=overrides or None)
        _CFG_PATH = config_path
        _DB = load_database()
    sink = CollectingSink(keep_frames=False, topics={"/apu/trend", "/apu/forecast"})
    pipe = Pipeline(_DB, _CFG, sink, listen_only=True)
    run = ScenarioRun(sc)
    for kind, obj in run:
        if kind == "frame":
            pipe.on_frame(obj)
    pipe.finish()
    labels = dict(run.labels)
    labels.update(extra)
    return sink.records.get("/apu/trend", []), labels


def run_cycles(items, processes: int | None = None):
    processes = processes or JOBS
    if processes <= 1:
        return [run_cycle(it) for it in items]
    with get_context("fork").Pool(processes) as pool:
        return pool.map(run_cycle, items, chunksize=1)


def degradation_series(d, overrides: dict | None = None, processes: int | None = None, config_path=None):
    """Plan a degradation, run every cycle through the pipeline (with the configuration at config_path,
    e.g. a type file): (plan, run records in cycle order)."""
    from sim.degrade import degradation_plan
    plan = degradation_plan(d)
    cp = None if config_path is None else str(config_path)
    out = run_cycles([(sc, extra, overrides, cp) for sc, extra in plan.cycles], processes)
    runs = []
    for recs, labels in out:
        r = [x for x in recs if x.get("kind") == "run"]
        rec = dict(r[-1]) if r else {"kind": "run"}
        rec["_labels"] = labels
        runs.append(rec)
    return plan, runs


def trend_values(runs, parameter: str):
    return [r.get(parameter) if r.get(parameter) is not None else math.nan for r in runs]


def forecasts_along(plan, runs, config: dict | None = None):
    """(cycle index, true cycles to limit, CyclesToLimit, naive) after each cycle."""
    from gateway.config import load_config
    from gateway.trend.forecast import naive_cycles_to_limit
    from gateway.trend.series import PARAMETERS, forecast_parameter
    config = config or load_config()
    deg = runs[0]["_labels"]["degradation"]
    key = deg["trend_parameter"]
    spec = PARAMETERS[key]
    limit = spec.limit(config)
    vals = trend_values(runs, key)
    out = []
    for i in range(len(runs)):
        c = forecast_parameter(config, key, list(range(i + 1)), vals[: i + 1])
        naive = naive_cycles_to_limit(vals[: i + 1], limit, spec.direction)
        out.append((i, runs[i]["_labels"]["degradation"]["true_cycles_to_limit"], c, naive))
    return out


def _at(along, eol: float, lam: float, alpha: float) -> dict:
    """The forecast made at lambda of the true life: truth, median, interval, covered, alpha-lambda."""
    from gateway.trend.forecast import alpha_lambda
    i = min(int(round(lam * eol)), len(along) - 1)
    _, truth, c, naive = along[i]
    med = c.median if c.status == "forecast" else None
    covered = c.status == "forecast" and c.lo <= truth and (c.hi is None or truth <= c.hi)
    return {"i": i, "truth": truth, "median": med, "lo": c.lo, "hi": c.hi, "status": c.status,
            "covered": covered, "alpha_lambda": alpha_lambda(truth, med, alpha), "naive": naive,
            "naive_alpha_lambda": alpha_lambda(truth, naive, alpha)}


def score(plan, runs, config=None, alpha: float = 0.2, lambdas=(0.5, 0.75)):
    """alpha-lambda and interval coverage at each lambda (the first also at the top level, with i_half),
    and the prognostic horizon (method, naive)."""
    from gateway.trend.forecast import prognostic_horizon
    along = forecasts_along(plan, runs, config)
    eol = plan.life_cycles
    at = {lam: _at(along, eol, lam, alpha) for lam in lambdas if lam * eol <= len(along) - 0.5}
    t = [a[0] for a in along]
    r = [a[1] for a in along]
    ph = prognostic_horizon(t, r, [a[2].median if a[2].status == "forecast" else None for a in along], eol, alpha)
    ph_naive = prognostic_horizon(t, r, [a[3] for a in along], eol, alpha)
    first = at[lambdas[0]]
    return {**{k: v for k, v in first.items() if k != "i"}, "i_half": first["i"], "at": at,
            "ph": ph, "ph_naive": ph_naive, "eol": eol}


def healthy_crossings(d, config=None, processes: int | None = None, config_path=None) -> tuple[int, int]:
    """(forecasts of a crossing, forecasts made) over every cycle of the same unit without degradation,
    for every trended parameter with a limit: a healthy unit must get none."""
    from dataclasses import replace
    from gateway.config import load_config
    from gateway.trend.series import PARAMETERS, forecast_parameter
    config = config or load_config(config_path)
    _, runs = degradation_series(replace(d, rate=0.0, initial=0.0), processes=processes, config_path=config_path)
    n_cross = n = 0
    for key in PARAMETERS:
        vals = trend_values(runs, key)
        for i in range(len(runs)):
            c = forecast_parameter(config, key, list(range(i + 1)), vals[: i + 1])
            n += c.status != "too_few"
            n_cross += c.status in ("forecast", "at_limit")
    return n_cross, n


def _num(v, nd: int = 1, none: str = "-") -> str:
    return none if v is None else f"{v:.{nd}f}"


def _note(lam: float, a: dict) -> str:
    return (f"lambda {lam}: truth {a['truth']:.1f} forecast {_num(a['median'])} [{_num(a['lo'])}, "
            f"{_num(a['hi'], none='open')}] naive {_num(a['naive'], 0)}")


MODES = (("turbine", 2.5), ("oil_pump", 1.5), ("bearing", 0.05))


def score_type(seeds, quick: bool = False, apu_type: str = "apu131", config_path=None, limits: dict | None = None,
               healthy_seeds=(17, 18), healthy_cycles: int = 40, prefix: str = "prognostics", modes=MODES):
    """The figures of one APU type: a degradation run per seed (the modes in turn), scored at half and
    three quarters of life, and healthy units; config_path: the gateway's configuration (a type file),
    limits: mode -> the limit the simulator's truth is taken at (the type file's, None: the defaults)."""
    from gateway.config import load_config
    from sim.degrade import Degradation, degradation_plan
    config = load_config(config_path)
    lambdas = (0.5, 0.75)
    scores, notes = [], []
    for j, seed in enumerate(seeds):
        mode, rate = modes[j % len(modes)]
        lim = None if limits is None else limits[mode]
        life = degradation_plan(Degradation(mode, rate, 1, seed=seed, duration_s=60.0, apu_type=apu_type,
                                            limit=lim)).life_cycles
        n = int(math.ceil(life * (0.55 if quick else 0.9)))
        d = Degradation(mode, rate, max(n, 10), seed=seed, duration_s=60.0, apu_type=apu_type, limit=lim)
        plan, runs = degradation_series(d, config_path=config_path)
        s = score(plan, runs, config=config, lambdas=lambdas)
        scores.append(s)
        notes.append(f"{mode}/{seed}: " + ", ".join(_note(lam, a) for lam, a in s["at"].items()))
    healthy = [Degradation(m, 0.0, healthy_cycles, seed=seed, duration_s=60.0, apu_type=apu_type,
                           limit=None if limits is None else limits[m])
               for (m, _), seed in zip(modes, healthy_seeds)]
    cross = [healthy_crossings(d, config=config, config_path=config_path) for d in healthy]
    figs = []
    for lam in lambdas:
        got = [s["at"][lam] for s in scores if lam in s["at"]]
        if not got:
            continue
        k = len(got)
        figs.append(Figure(f"{prefix}_alpha_lambda_accuracy_l{int(lam * 100)}",
                           sum(a["alpha_lambda"] for a in got) / k,
                           f"naive_last_slope_alpha_lambda_accuracy_l{int(lam * 100)}",
                           sum(a["naive_alpha_lambda"] for a in got) / k,
                           f"{apu_type}: alpha 0.2, lambda {lam}, {k} degradation runs (60 s cycles through the pipeline)"))
        figs.append(Figure(f"{prefix}_interval_coverage_l{int(lam * 100)}", sum(a["covered"] for a in got) / k,
                           None, None, f"90 % interval covers the truth at lambda {lam}"))
    n = len(scores)
    figs.append(Figure(f"{prefix}_horizon_cycles", sum(s["ph"] for s in scores) / n,
                       "naive_last_slope_horizon_cycles", sum(s["ph_naive"] for s in scores) / n,
                       "mean prognostic horizon, alpha 0.2 of the end of life"
                       + (" (runs cut at 55 % of life)" if quick else " (runs to 90 % of life)") + "; " + "; ".join(notes)))
    figs.append(Figure(f"{prefix}_healthy_crossing_forecasts", sum(c for c, _ in cross), None, None,
                       f"forecasts of a limit crossing on {len(healthy)} healthy units ({sum(m for _, m in cross)} "
                       f"forecasts, every parameter after every cycle)"))
    return figs


def run(quick: bool = False):
    seeds = [11, 12] if quick else [11, 12, 13, 14, 15, 16]
    return score_type(seeds, quick, healthy_seeds=(17,) if quick else (17, 18), healthy_cycles=20 if quick else 40)


if __name__ == "__main__":
    for f in run("--quick" in sys.argv):
        print(f)
