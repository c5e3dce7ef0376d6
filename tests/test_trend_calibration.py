"""The trend's calibration: the fuel schedule and the ambient/load corrections fitted from healthy logs
(gateway.trend.calibration), written by the calibration command into the type file, and checked on
other healthy cycles spread over the simulator's ambient range (inlet 250-320 K, 70-103 kPa, i.e. 0 to
about 3 km): the corrected EGT margin and peak start EGT do not depend on inlet temperature or altitude."""

from __future__ import annotations

import math
from dataclasses import replace

import can
import numpy as np
import pytest

from gateway.cli import main as apugw
from gateway.config import load_config
from gateway.estimation.calibrate import model_only_main as calibrate_main
from gateway.trend import correction as corr
from gateway.trend.calibration import fit_correction, fit_fuel_schedule, healthy_runs, replay_trend
from sim.degrade import Degradation, healthy_plan
from sim.scenario import run_scenario


def test_fuel_schedule_recovered_from_samples():
    rng = np.random.default_rng(1)
    n = 4000
    tin, pamb = rng.uniform(250, 320, n), rng.uniform(70, 103, n)
    load, bleed = rng.uniform(0, 90, n), rng.choice([0.0, 40.0, 80.0], n)
    air = (pamb / 101.325) / np.sqrt(tin / 288.15)
    w = (120.0 + 50.0 * bleed / 100) * air - 5.0 + 0.4 * load + rng.normal(0, 2.0, n)
    s = fit_fuel_schedule(np.column_stack([w, load, bleed, tin, pamb]))
    assert s.drag_kgh == pytest.approx(120.0, abs=1.0) and s.bleed_kgh == pytest.approx(50.0, abs=1.0)
    assert s.const_kgh == pytest.approx(-5.0, abs=1.0) and s.per_kw == pytest.approx(0.4, abs=0.01)
    assert s.rms_kgh == pytest.approx(2.0, rel=0.1)
    # one ambient only: the drag and the constant cannot be told apart
    from gateway.errors import UsageError
    flat = np.column_stack([w, load, bleed, np.full(n, 288.15), np.full(n, 101.325)])
    with pytest.raises(UsageError, match="do not vary ambient"):
        fit_fuel_schedule(flat)
    # given the configuration's schedule, what the samples cannot tell keeps its value
    given = {"fuel_drag_kgh": 120.0, "fuel_bleed_kgh": 7.0, "fuel_const_kgh": 0.0, "fuel_per_kw": 0.0}
    no_bleed = np.column_stack([w - 50.0 * bleed / 100 * air, load, np.zeros(n), tin, pamb])
    s = fit_fuel_schedule(no_bleed, given)
    assert s.kept == ("fuel_bleed_kgh",) and s.bleed_kgh == 7.0
    assert s.drag_kgh == pytest.approx(120.0, abs=1.0) and s.per_kw == pytest.approx(0.4, abs=0.01)


def test_correction_recovered_from_records():
    rng = np.random.default_rng(2)
    recs = []
    for _ in range(40):
        tin, pamb, load, bleed = rng.uniform(250, 320), rng.uniform(70, 103), rng.uniform(25, 65), rng.uniform(0, 60)
        h = corr.pressure_altitude_km(pamb)
        m = 200.0 - 0.8 * (tin - 288.15) - 13.0 * h + 0.1 * (load - 45.0) + rng.normal(0, 3.0)
        recs.append({"kind": "run", "inlet_temp_k": tin, "ambient_pressure_kpa": pamb, "load_kw": load,
                     "bleed_pct": bleed, "egt_margin_k": m, "peak_start_egt_k": 800.0 + 2.0 * (tin - 288.15)})
    c = fit_correction(recs, "egt_margin_k", 45.0, 0.0)
    assert c.fitted == (True, True, True, True) and c.n == 40
    assert c.kept[:2] == (True, True) and c.kept[3] is False       # the real terms stand out, bleed does not
    for got, want, se in zip(c.coefficients, (-0.8, -13.0, 0.1, 0.0), c.std_errors):
        assert abs(got - want) < 3.5 * se + 1e-9, (c.coefficients, c.std_errors)
    assert c.scatter_schedule > 15.0 and c.scatter_corrected == pytest.approx(3.0, rel=0.3)
    s = fit_correction(recs, "peak_start_egt_k", 45.0, 0.0)
    assert s.fitted == (True, True, False, False) and s.coefficients[0] == pytest.approx(2.0, abs=1e-6)
    # corrected values of the records no longer depend on the inlet temperature
    x = [corr.regressors(r, 45.0, 0.0) for r in recs]
    y = [corr.correct({"egt_margin_k": r["egt_margin_k"]}, xi, {"egt_margin_k": list(c.coefficients)})["egt_margin_k"]
         for r, xi in zip(recs, x)]
    assert abs(np.polyfit([xi[0] for xi in x], y, 1)[0]) < 0.1
    assert fit_correction(recs[:4], "egt_margin_k", 45.0, 0.0).fitted == (False,) * 4    # too few: none


def test_correction_without_a_real_dependence_leaves_the_level_alone():
    """12 healthy cycles whose oil pressure depends on nothing, run at 15-26 kW against a 45 kW reference:
    a term fitted to noise, applied 20-30 kW outside the cycles' range, would move every corrected
    reading (by 10-30 kPa at sd 5 kPa); the terms that do not stand out are dropped."""
    for seed in range(20):
        rng = np.random.default_rng(seed)
        recs = [{"kind": "run", "inlet_temp_k": rng.uniform(240, 315), "ambient_pressure_kpa": rng.uniform(62, 103),
                 "load_kw": rng.uniform(15, 26), "bleed_pct": 0.0, "oil_pressure_ref_kpa": 300.0 + rng.normal(0, 5.0)}
                for _ in range(12)]
        c = fit_correction(recs, "oil_pressure_ref_kpa", 45.0, 0.0)
        x = [corr.regressors(r, 45.0, 0.0) for r in recs]
        level = np.mean([corr.correct({"oil_pressure_ref_kpa": r["oil_pressure_ref_kpa"]}, xi,
                                      {"oil_pressure_ref_kpa": list(c.coefficients)})["oil_pressure_ref_kpa"]
                         for r, xi in zip(recs, x)])
        assert abs(level - 300.0) < 6.0, (seed, level, c.coefficients, c.std_errors)
        assert all(abs(v) >= 3.0 * e for v, e, k in zip(c.coefficients, c.std_errors, c.kept) if k)


def _logs(d, seeds, per_unit):
    paths = []
    for seed in seeds:
        for i, sc in enumerate(healthy_plan(Degradation("turbine", 0.0, per_unit, seed=seed, duration_s=60.0))):
            res = run_scenario(replace(sc, t0=0.0))
            p = d / f"u{seed}_c{i:02d}.log"
            with can.Logger(str(p)) as log:
                for m in res.frames:
                    log.on_message_received(m)
            paths.append(p)
    return paths


@pytest.fixture(scope="module")
def type_file(tmp_path_factory):
    """The calibration command on 12 healthy cycles of two units: [model] and [trend] in one type file."""
    d = tmp_path_factory.mktemp("cal")
    out = d / "type.toml"
    assert calibrate_main([str(p) for p in _logs(d, (600, 601), 6)] + ["-o", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def check_records(type_file, tmp_path_factory):
    """16 other healthy cycles (two other units) through the gateway with the calibrated type file."""
    d = tmp_path_factory.mktemp("check")
    cfg = load_config(type_file)
    return [r for p in _logs(d, (610, 611), 8) for r in healthy_runs(replay_trend(p, cfg)[0])]


def _ambient_slopes(records, key, raw=False):
    """OLS of the parameter on [1, T_in - 288.15, h_p]: (slopes, standard errors)."""
    y = np.array([(r["uncorrected"] if raw else r)[key] for r in records])
    X = np.column_stack([np.ones(len(y)), [r["inlet_temp_k"] - 288.15 for r in records],
                         [r["pressure_altitude_km"] for r in records]])
    b, *_ = np.linalg.lstsq(X, y, rcond=None)
    e = y - X @ b
    cov = float(e @ e) / (len(y) - 3) * np.linalg.inv(X.T @ X)
    return b[1:], np.sqrt(np.diag(cov))[1:]


@pytest.mark.slow
def test_type_file_holds_the_trend_calibration(type_file):
    text = type_file.read_text()
    assert "[model]" in text and "[trend]" in text and "[trend.correction]" in text
    assert "residual scatter" in text and "egt_margin_k" in text
    cfg = load_config(type_file)                              # a valid configuration
    shipped = load_config()
    assert cfg["trend"]["fuel_drag_kgh"] != shipped["trend"]["fuel_drag_kgh"]
    assert any(v != 0.0 for v in cfg["trend"]["correction"]["peak_start_egt_k"])


@pytest.mark.slow
def test_corrected_margin_does_not_depend_on_ambient(check_records):
    recs = check_records
    assert len(recs) >= 14
    tin = [r["inlet_temp_k"] for r in recs]
    alt = [r["pressure_altitude_km"] for r in recs]
    assert max(tin) - min(tin) > 35.0 and max(alt) - min(alt) > 1.5        # spread over ambient and altitude
    for key in ("egt_margin_k", "peak_start_egt_k"):
        slopes, se = _ambient_slopes(recs, key)
        assert np.all(np.abs(slopes) <= 3.0 * se), (key, slopes, se)
    # the test can fail: without the correction the start EGT rises with the inlet temperature
    slopes, se = _ambient_slopes(recs, "peak_start_egt_k", raw=True)
    assert slopes[0] > 5.0 * se[0], (slopes, se)


@pytest.mark.slow
def test_forecast_refuses_a_type_file_without_limits(type_file, tmp_path, capsys):
    store = tmp_path / "t.sqlite"
    from gateway.trend.store import TrendStore
    with TrendStore(store) as st:
        st.add("SN1", [{"t": float(i), "kind": "run", "egt_margin_k": 100.0 - i} for i in range(8)], "s")
    capsys.readouterr()
    assert apugw(["trend", "show", "--unit", "SN1", "--store", str(store), "--config", str(type_file)]) == 2
    err = capsys.readouterr().err
    assert str(type_file) in err and "trend.limits.egt_running_limit_k" in err
    with_limits = tmp_path / "type_with_limits.toml"
    with_limits.write_text(type_file.read_text() + "\n[trend.limits]\negt_running_limit_k = 1000.0\n"
                           "egt_start_limit_k = 1200.0\nstart_time_limit_s = 50.0\noil_pressure_min_kpa = 200.0\n")
    assert apugw(["trend", "show", "--unit", "SN1", "--store", str(store), "--config", str(with_limits)]) == 2
    assert "trend.limits.vibration_max_mm_s" in capsys.readouterr().err
    with_limits.write_text(with_limits.read_text() + "vibration_max_mm_s = 6.0\n")
    assert apugw(["trend", "show", "--unit", "SN1", "--store", str(store), "--config", str(with_limits)]) == 0
    assert "<= 6 mm/s" in capsys.readouterr().out
    # the shipped configuration has its type's limits, and a file that only tunes the forecast needs none
    assert apugw(["trend", "show", "--unit", "SN1", "--store", str(store)]) == 0
    tune = tmp_path / "tune.toml"
    tune.write_text("[trend.forecast]\nhorizon_cycles = 300.0\n")
    assert apugw(["trend", "show", "--unit", "SN1", "--store", str(store), "--config", str(tune)]) == 0
    assert math.isfinite(load_config(tune)["trend"]["forecast"]["horizon_cycles"])


@pytest.mark.slow
def test_in_run_forecast_takes_the_type_files_limits(type_file, tmp_path, capsys):
    """apugw replay with a type file without limits diagnoses but forecasts nothing (said, not a silent
    default: `trend show` refuses it), and forecasts against the type file's own limits when it has them."""
    from gateway.recording.reader import iter_json
    log = tmp_path / "egt.mcap"
    assert apugw(["sim", "--duration", "120", "--seed", "3", "--fault", "egt_overtemp", "--onset", "40",
                  "--magnitude", "80", "--ramp", "10", "-o", str(log)]) == 0
    capsys.readouterr()
    bare = tmp_path / "replayed_bare.mcap"
    assert apugw(["replay", str(log), "--config", str(type_file), "--log", str(bare)]) == 0
    err = capsys.readouterr().err
    assert str(type_file) in err and "trend.limits.egt_running_limit_k" in err and "forecast is off" in err
    assert list(iter_json(bare, "/apu/forecast")) == []
    assert any(h["alarms"] for h in iter_json(bare, "/apu/health"))      # the diagnosis went on
    limits = ("egt_start_limit_k = 1200.0\nstart_time_limit_s = 50.0\noil_pressure_min_kpa = 200.0\n"
              "vibration_max_mm_s = 6.0\n")
    egt = {}
    for running in (1000.0, 1050.0):
        cfg = tmp_path / f"type_{running:.0f}.toml"
        cfg.write_text(type_file.read_text() + f"\n[trend.limits]\negt_running_limit_k = {running}\n" + limits)
        out = tmp_path / f"replayed_{running:.0f}.mcap"
        assert apugw(["replay", str(log), "--config", str(cfg), "--log", str(out)]) == 0
        egt[running] = [r["limit"] for r in iter_json(out, "/apu/forecast") if r["parameter"] == "egt_offset"]
    assert egt[1000.0] and len(egt[1000.0]) == len(egt[1050.0])
    assert [b - a for a, b in zip(egt[1000.0], egt[1050.0])] == pytest.approx([50.0] * len(egt[1000.0]))
