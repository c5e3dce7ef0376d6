"""Prognostics figures: cycles-to-limit forecasts on simulated degradation runs, scored by NASA's metrics.

    python bench/run.py --only trend [--quick]

For each seed: a degradation run (sim.degrade, one unit, magnitude growing per cycle with scatter) is
put through the real gateway pipeline (frames -> decode -> assembly -> EKF/classifier) with the
TrendMonitor as an observer; the run records' trended parameter is forecast (gateway.trend.forecast)
after every cycle. Figures:

- prognostics_alpha_lambda_accuracy: fraction of seeds whose forecast made at half the true life
  (lambda = 0.5) lies within +-20 % of the true cycles to limit (alpha = 0.2), beside the naive
  baseline (slope of the last two records extrapolated to the limit).
- prognostics_horizon_cycles: mean prognostic horizon (alpha = 0.2 bounds around the truth, width
  alpha * end of life), beside the naive baseline's.
- prognostics_interval_coverage: fraction of those half-life forecasts whose interval covers the truth.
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
_DB = None


def run_cycle(item):
    """One cycle through the gateway: (scenario, extra labels) -> (run records, labels)."""
    global _CFG, _DB
    from gateway.config import load_config
    from gateway.contract import load_database
    from gateway.pipeline import CollectingSink, Pipeline
    from sim.scenario import ScenarioRun
    sc, extra, overrides = item
    if _CFG is None or overrides:
        _CFG = load_config(overrides=overrides or None)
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
    processes = processes or min(2, os.cpu_count() or 1)
    if processes <= 1:
        return [run_cycle(it) for it in items]
    with get_context("fork").Pool(processes) as pool:
        return pool.map(run_cycle, items, chunksize=1)


def degradation_series(d, overrides: dict | None = None, processes: int | None = None):
    """Plan a degradation, run every cycle through the pipeline: (plan, run records in cycle order)."""
    from sim.degrade import degradation_plan
    plan = degradation_plan(d)
    out = run_cycles([(sc, extra, overrides) for sc, extra in plan.cycles], processes)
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


def score(plan, runs, config=None, alpha: float = 0.2):
    """alpha-lambda at lambda = 0.5, interval coverage there, and the prognostic horizon (method, naive)."""
    from gateway.trend.forecast import alpha_lambda, prognostic_horizon
    along = forecasts_along(plan, runs, config)
    eol = plan.life_cycles
    i_half = int(round(0.5 * eol))
    i_half = min(i_half, len(along) - 1)
    _, truth, c, naive = along[i_half]
    med = c.median if c.status == "forecast" else None
    covered = c.status == "forecast" and c.lo <= truth and (c.hi is None or truth <= c.hi)
    t = [a[0] for a in along]
    r = [a[1] for a in along]
    ph = prognostic_horizon(t, r, [a[2].median if a[2].status == "forecast" else None for a in along], eol, alpha)
    ph_naive = prognostic_horizon(t, r, [a[3] for a in along], eol, alpha)
    return {"truth": truth, "median": med, "lo": c.lo, "hi": c.hi, "status": c.status, "covered": covered,
            "alpha_lambda": alpha_lambda(truth, med, alpha), "naive": naive,
            "naive_alpha_lambda": alpha_lambda(truth, naive, alpha), "ph": ph, "ph_naive": ph_naive,
            "i_half": i_half, "eol": eol}


def run(quick: bool = False):
    from sim.degrade import Degradation
    seeds = [11, 12] if quick else [11, 12, 13, 14, 15, 16]
    modes = [("turbine", 2.5), ("oil_pump", 1.5), ("bearing", 0.05)]
    scores = []
    notes = []
    for j, seed in enumerate(seeds):
        mode, rate = modes[j % len(modes)]
        from sim.degrade import degradation_plan
        d = Degradation(mode, rate, 1, seed=seed, duration_s=60.0)
        life = degradation_plan(d).life_cycles
        n = int(math.ceil(life * (0.55 if quick else 0.9)))
        d = Degradation(mode, rate, max(n, 10), seed=seed, duration_s=60.0)
        plan, runs = degradation_series(d)
        s = score(plan, runs)
        scores.append(s)
        notes.append(f"{mode}/{seed}: truth {s['truth']:.0f} forecast {s['median']} naive "
                     f"{'-' if s['naive'] is None else round(s['naive'])}")
    n = len(scores)
    acc = sum(s["alpha_lambda"] for s in scores) / n
    acc_naive = sum(s["naive_alpha_lambda"] for s in scores) / n
    cov = sum(s["covered"] for s in scores) / n
    ph = sum(s["ph"] for s in scores) / n
    ph_naive = sum(s["ph_naive"] for s in scores) / n
    return [
        Figure("prognostics_alpha_lambda_accuracy", acc, "naive_last_slope_alpha_lambda_accuracy", acc_naive,
               f"alpha 0.2, lambda 0.5, {n} degradation runs (60 s cycles through the pipeline); " + "; ".join(notes)),
        Figure("prognostics_interval_coverage", cov, None, None, "90 % interval covers the truth at lambda 0.5"),
        Figure("prognostics_horizon_cycles", ph, "naive_last_slope_horizon_cycles", ph_naive,
               "mean prognostic horizon, alpha 0.2 of the end of life" + (" (runs cut at 55 % of life)" if quick else
                                                                          " (runs to 90 % of life)")),
    ]


if __name__ == "__main__":
    for f in run("--quick" in sys.argv):
        print(f)
