"""Trend forecasting on simulated degradation through the real gateway pipeline, and on healthy units.

The runner (bench/bench_trend.py) puts each cycle's frames through gateway.pipeline.Pipeline with a
CollectingSink and the TrendMonitor as an observer, then mon.finish(t), two processes at a time.
The 50-cycle degradations are marked slow (about 1.5 min each on 2 cores); a 16-cycle one runs always.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from gateway.config import load_config
from gateway.trend import forecast as fc
from gateway.trend.series import PARAMETERS, forecast_parameter
from sim.degrade import DEFAULT_LIMITS, REFERENCE_BLEED_PCT, REFERENCE_LOAD_KW, Degradation

_spec = importlib.util.spec_from_file_location("bench_trend", Path(__file__).resolve().parent.parent / "bench" / "bench_trend.py")
bt = importlib.util.module_from_spec(_spec)
sys.modules["bench_trend"] = bt
_spec.loader.exec_module(bt)


def test_sim_mirrors_gateway_defaults():
    cfg = load_config()
    lim, tc = cfg["trend"]["limits"], cfg["trend"]
    assert DEFAULT_LIMITS == {"turbine": lim["egt_running_limit_k"], "oil_pump": lim["oil_pressure_min_kpa"],
                              "bearing": lim["vibration_max_mm_s"]}
    assert REFERENCE_LOAD_KW == tc["reference_load_kw"] and REFERENCE_BLEED_PCT == tc["reference_bleed_pct"]


def test_alpha_lambda_and_horizon_definitions():
    assert fc.alpha_lambda(50, 59.9) and fc.alpha_lambda(50, 40.1)
    assert not fc.alpha_lambda(50, 60.5) and not fc.alpha_lambda(50, None)
    t = np.arange(10.0)
    truth = 10.0 - t
    pred = truth.copy()
    pred[:4] += 5.0                  # outside +-0.2*10 until t = 4
    assert fc.prognostic_horizon(t, truth, pred, eol=10.0) == 6.0
    pred[-1] = 5.0                   # the last prediction wrong: no horizon
    assert fc.prognostic_horizon(t, truth, pred, eol=10.0) == 0.0


def test_linear_forecast_interval_covers_on_synthetic_series():
    rng = np.random.default_rng(3)
    hits = 0
    for _ in range(50):
        k = np.arange(40)
        y = 100 - 2.0 * k + rng.normal(0, 3, k.size)
        c = fc.cycles_to_limit("m", k, y, 0.0, "min", level=0.9)
        truth = 50 - 39
        hits += c.status == "forecast" and c.lo <= truth <= c.hi
    assert hits >= 40


def test_healthy_scatter_gives_no_crossing_in_horizon():
    """Healthy synthetic units with scatter (and a tiny drift) never get a "N cycles left"."""
    rng = np.random.default_rng(5)
    cfg = load_config()
    for _ in range(200):
        k = np.arange(30)
        y = 180.0 + rng.normal(0, 6, k.size)
        c = forecast_parameter(cfg, "egt_margin_k", k, y)
        assert c.status in ("no_trend", "beyond_horizon"), c


def test_chance_slope_at_few_records_is_no_trend():
    """A healthy unit's first 7 EGT margins with a chance fall (slope 3.6 se from zero, 5 degrees of
    freedom: a t-tail of ~0.8 %, not a 3-sigma event) get no crossing; the same slope-to-se ratio over
    40 records (a t-tail of ~2e-5) is a trend and gets its cycles left."""
    cfg = load_config()
    k = np.arange(7.0)
    y = 180.0 - 2.0 * k + 1.6 * np.array([1.5, -2.0, 0.5, 2.0, -1.0, -2.5, 1.5])
    fit = fc.fit_trend(k, y)
    assert fit.dof == 5 and 3.4 < -fit.slope_t < 3.7
    c = forecast_parameter(cfg, "egt_margin_k", k, y)
    assert c.status == "no_trend", c
    k = np.arange(40.0)
    y = 50.0 - 0.3 * k + np.random.default_rng(3).normal(0, 4, k.size)
    fit = fc.fit_trend(k, y)
    assert 4.0 < -fit.slope_t < 5.0
    c = forecast_parameter(cfg, "egt_margin_k", k, y)
    assert c.status == "forecast" and 100 < c.median < 160, c
    # the threshold: 5.5 se at 5 degrees of freedom, the normal 3 with many
    assert 5.4 < fc.slope_threshold(3.0, 5) < 5.6 and abs(fc.slope_threshold(3.0, 10_000) - 3.0) < 0.01


def _check_half_life(plan, runs, alpha=0.2):
    s = bt.score(plan, runs)
    assert s["status"] == "forecast", s
    assert abs(s["median"] - s["truth"]) <= alpha * s["truth"], s
    assert s["covered"], s
    return s


def test_degradation_16_cycles_forecast_at_half_life():
    # turbine, fast: life ~ 28 cycles, run 16 (the forecast is made at cycle ~14)
    plan, runs = bt.degradation_series(Degradation("turbine", 10.0, 16, seed=21, duration_s=60.0))
    assert 24 < plan.life_cycles < 32
    key = "egt_margin_k"
    vals = [r.get(key) for r in runs]
    assert sum(v is not None for v in vals) >= 15
    labels = runs[5]["_labels"]["degradation"]
    assert labels["cycle"] == 5 and math.isclose(labels["true_cycles_to_limit"], plan.life_cycles - 5)
    _check_half_life(plan, runs)


def test_healthy_unit_through_the_pipeline_has_no_forecast():
    plan, runs = bt.degradation_series(Degradation("bearing", 0.0, 10, seed=22, duration_s=60.0))
    cfg = load_config()
    recs = [r for r in runs if r.get("egt_margin_k") is not None]
    assert len(recs) >= 9
    for key in ("egt_margin_k", "oil_pressure_ref_kpa", "vibration_100_mm_s"):
        c = forecast_parameter(cfg, key, list(range(len(recs))), [r[key] for r in recs])
        assert c.status in ("no_trend", "beyond_horizon"), (key, c)


@pytest.mark.slow
@pytest.mark.parametrize("mode,rate,seed", [("turbine", 2.0, 31), ("oil_pump", 0.9, 32), ("bearing", 0.03, 33)])
def test_degradation_50_cycles_forecast_at_half_life(mode, rate, seed):
    d = Degradation(mode, rate, 1, seed=seed, duration_s=60.0)
    from sim.degrade import degradation_plan
    life = degradation_plan(d).life_cycles
    n = max(50, int(math.ceil(0.5 * life)) + 2)
    assert life / 2 <= n
    plan, runs = bt.degradation_series(Degradation(mode, rate, n, seed=seed, duration_s=60.0))
    _check_half_life(plan, runs)
