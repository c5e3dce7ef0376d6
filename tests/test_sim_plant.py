"""The bench ECU's plant: Figure 1 start plateaus, raw noise level, each fault's physical signature."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

from gateway.contract import load_database
from sim.scenario import Scenario, run_scenario

RATED = 50500.0
DUR = 85.0        # fault tests: a shorter cycle (start, run, load steps; no shutdown)
ONSET = 50.0
RAMP = 5.0


@lru_cache(maxsize=None)
def _run(**kw):
    return run_scenario(Scenario(**kw))


def run(**kw):
    return _run(**kw)


def truth_array(res, name):
    t = np.array([d["t"] for d in res.truth])
    return t, np.array([d[name] for d in res.truth])


def decoded(res, msg_name, sig):
    db = load_database()
    m = db.get_message_by_name(msg_name)
    ts, vs = [], []
    for f in res.frames:
        if f.arbitration_id == m.frame_id:
            ts.append(f.timestamp)
            vs.append(m.decode(f.data, decode_choices=False)[sig])
    return np.array(ts), np.array(vs, dtype=float)


def window(t, x, lo, hi):
    return x[(t >= lo) & (t < hi)]


@pytest.mark.parametrize("seed", [0, 5])
def test_start_follows_figure_1_plateaus_within_2_percent(seed):
    res = run(seed=seed)
    t, n = truth_array(res, "rotor_speed")
    for lo, hi, ref in [(2.5, 5.0, 10100), (9.0, 13.0, 15150), (24.5, 26.0, 35100), (30.0, 32.0, 43800),
                        (37.0, 44.0, 50500)]:
        seg = window(t, n, lo, hi)
        assert abs(seg.mean() / ref - 1) < 0.02, (lo, hi, ref, seg.mean())
    # starter on during the start, cut by ~55 % speed; modes go START -> ACCEL -> RUN/LOAD
    _, starter = decoded(res, "APU_Control", "StarterOn")
    tc, mode = decoded(res, "APU_Control", "Mode")

    on_until = tc[starter > 0].max()
    n_at_cut = np.interp(on_until, t, n)
    assert 0.45 * RATED < n_at_cut < 0.62 * RATED
    from gateway.contract import MODES
    seen = [MODES[int(m)] for m in mode]
    assert seen[0] == "START" and "ACCEL" in seen and "RUN" in seen and "LOAD" in seen
    assert "COOLDOWN" in seen and seen[-1] in ("SHUTDOWN", "OFF")


def test_raw_rmse_is_the_papers_raw_row_within_10_percent():
    res = run(seed=3)
    t, _ = truth_array(res, "rotor_speed")
    for msg, sig, name, target in [("APU_EngineData1", "RotorSpeed", "rotor_speed", 820.0),
                                   ("APU_EngineData1", "EGT", "egt", 12.4),
                                   ("APU_EngineData2", "OilPressure", "oil_pressure", 18.7),
                                   ("APU_EngineData1", "FuelFlow", "fuel_flow", 1.5),
                                   ("APU_EngineData2", "Vibration", "vibration", 0.25)]:
        ts, y = decoded(res, msg, sig)
        _, x = truth_array(res, name)
        # frames go out 0..3 ms after their tick; the truth is at the tick
        idx = np.rint((ts - t[0]) / 0.01).astype(int)
        err = y - x[idx]
        if name in ("fuel_flow", "vibration"):
            ok = x[idx] > 5 * target          # away from the DBC's zero clip
            err = err[ok]
        rmse = float(np.sqrt(np.mean(err ** 2)))
        assert abs(rmse / target - 1) < 0.10, (name, rmse)


def _compare(fault, **kw):
    healthy = run(seed=11, duration_s=DUR)
    faulty = run(seed=11, duration_s=DUR, fault=fault, onset_s=kw.pop("onset_s", ONSET), ramp_s=RAMP, **kw)
    return healthy, faulty


def _diff(h, f, name, lo, hi):
    t, a = truth_array(h, name)
    _, b = truth_array(f, name)
    return window(t, b - a, lo, hi)


def _before_onset_identical(h, f, until):
    for name in ("rotor_speed", "egt", "oil_pressure", "fuel_flow", "vibration"):
        d = _diff(h, f, name, 0.0, until)
        assert np.all(d == 0.0), name


def test_egt_overtemp_runs_hot_with_a_little_more_fuel_at_the_same_speed():
    m = 60.0
    h, f = _compare("egt_overtemp", magnitude=m)
    _before_onset_identical(h, f, ONSET)
    lo, hi = ONSET + RAMP + 5.0, DUR
    degt = _diff(h, f, "egt", lo, hi)
    assert 0.5 * m < degt.mean() < 1.1 * m
    t, wf_h = truth_array(h, "fuel_flow")
    _, wf_f = truth_array(f, "fuel_flow")
    ratio = window(t, wf_f / np.maximum(wf_h, 1e-9), lo, hi).mean()
    assert 1.0 + 0.6 * 0.0005 * m < ratio < 1.0 + 1.4 * 0.0005 * m      # ~ +0.5 % per 10 K
    assert abs(_diff(h, f, "rotor_speed", lo, hi).mean()) < 20.0
    assert np.abs(_diff(h, f, "rotor_speed", lo, hi)).max() < 150.0
    assert np.abs(_diff(h, f, "oil_pressure", lo, hi)).max() < 1.0
    assert np.abs(_diff(h, f, "vibration", lo, hi)).max() < 0.02


def test_hung_start_stalls_below_idle_and_takes_much_longer():
    h, f = _compare("hung_start", magnitude=0.5, onset_s=0.0)
    t_h, t_f = h.labels["start_complete_s"], f.labels["start_complete_s"]
    assert t_f is not None and t_f > t_h + 8.0
    t, n_h = truth_array(h, "rotor_speed")
    _, n_f = truth_array(f, "rotor_speed")
    # a plateau below idle: slow progress for a while during the start
    seg = window(t, n_f, 20.0, 32.0)
    assert seg.max() < 0.6 * RATED and seg.max() - seg.min() < 0.1 * RATED
    assert window(t, n_h, 33.0, 34.0).mean() > 0.95 * RATED
    # afterwards: the same engine
    lo = t_f + 15.0
    assert abs(_diff(h, f, "rotor_speed", lo, DUR).mean()) < 30.0
    assert np.abs(_diff(h, f, "egt", lo, DUR)).max() < 5.0
    assert np.abs(_diff(h, f, "vibration", lo, DUR)).max() < 0.05
    assert np.abs(_diff(h, f, "oil_pressure", lo, DUR)).max() < 3.0
    assert f.truth[0]["fault_level"] == 1.0 and f.truth[-1]["fault_level"] == 0.0


def test_oil_pressure_drop_falls_below_the_schedule_and_oil_warms():
    m = 60.0
    h, f = _compare("oil_pressure_drop", magnitude=m)
    _before_onset_identical(h, f, ONSET)
    lo, hi = ONSET + RAMP + 3.0, DUR
    dp = _diff(h, f, "oil_pressure", lo, hi)
    assert -1.1 * m < dp.mean() < -0.9 * m
    dt_oil = _diff(h, f, "oil_temp", hi - 5.0, hi)
    assert 0.5 < dt_oil.mean() < 0.05 * m + 0.1
    for name, tol in (("rotor_speed", 1.0), ("egt", 0.05), ("fuel_flow", 0.01), ("vibration", 1e-6)):
        assert np.abs(_diff(h, f, name, lo, hi)).max() < tol, name


def test_fuel_flow_anomaly_departs_from_the_command_while_speed_holds():
    m = 0.10
    h, f = _compare("fuel_flow_anomaly", magnitude=m)
    lo, hi = ONSET + RAMP + 5.0, DUR

    def ratio(res):
        tc, cmd = decoded(res, "APU_Control", "FuelCommand")
        t, wf = truth_array(res, "fuel_flow")
        idx = np.rint((tc - t[0]) / 0.01).astype(int)
        sel = (tc >= lo) & (tc < hi)
        return float(np.mean(wf[idx][sel] / (cmd[sel] * 2.0)))   # FuelCommand 100 % = 200 kg/h

    assert abs(ratio(f) / ratio(h) - (1 + m)) < 0.02
    assert abs(_diff(h, f, "rotor_speed", lo, hi).mean()) < 20.0
    assert np.abs(_diff(h, f, "fuel_flow", lo, hi)).mean() < 1.0      # the governor re-trims
    assert np.abs(_diff(h, f, "egt", lo, hi)).mean() < 3.0            # EGT follows the actual fuel
    assert np.abs(_diff(h, f, "oil_pressure", lo, hi)).max() < 1.0      # << 18.7 kPa noise
    assert np.abs(_diff(h, f, "vibration", lo, hi)).max() < 0.01


def test_high_vibration_grows_with_speed_squared():
    m = 2.0
    h, f = _compare("high_vibration", magnitude=m)
    _before_onset_identical(h, f, ONSET)
    lo, hi = ONSET + RAMP + 2.0, DUR
    t, n = truth_array(f, "rotor_speed")
    dv = _diff(h, f, "vibration", lo, hi)
    expect = m * (window(t, n, lo, hi) / RATED) ** 2
    assert np.abs(dv - expect).max() < 0.05 * m
    for name in ("rotor_speed", "egt", "oil_pressure", "fuel_flow"):
        assert np.all(_diff(h, f, name, 0.0, DUR) == 0.0), name


@pytest.mark.parametrize("kind", ["bias", "drift", "stuck"])
def test_sensor_fault_changes_only_the_reading(kind):
    sigma = 12.2
    h, f = _compare("sensor_fault", magnitude=4.0, sensor="egt", kind=kind)
    for name in ("rotor_speed", "egt", "oil_pressure", "fuel_flow", "vibration"):
        assert np.all(_diff(h, f, name, 0.0, DUR) == 0.0), name
    ts, y_h = decoded(h, "APU_EngineData1", "EGT")
    _, y_f = decoded(f, "APU_EngineData1", "EGT")
    _, n_h = decoded(h, "APU_EngineData1", "RotorSpeed")
    _, n_f = decoded(f, "APU_EngineData1", "RotorSpeed")
    assert np.array_equal(n_h, n_f)                       # other sensors untouched
    d = y_f - y_h
    assert np.all(d[ts < ONSET] == 0.0)
    after = ts >= ONSET + RAMP
    if kind == "bias":
        assert np.allclose(d[ts >= ONSET], 4.0 * sigma, atol=0.11)
    elif kind == "drift":
        mid = (ts >= ONSET + RAMP / 2) & (ts < ONSET + RAMP / 2 + 0.01)
        assert np.allclose(d[mid], 2.0 * sigma, atol=0.2)
        assert np.allclose(d[after], 4.0 * sigma, atol=0.11)
    else:
        assert np.ptp(y_f[ts >= ONSET]) == 0.0
