"""SignatureTracker: the operating-point model of the healthy reference keeps a fault whose ramp overlaps
a load step, where the fast-following reference absorbs it; a healthy unit's mismatch that moves with the
load is predicted, not shown as a fault."""

import numpy as np

from gateway.diagnosis.signature import SignatureTracker
from gateway.estimation.model import N_STATE

SCALE = np.array([18.0, 28.0, 0.02, 0.375, 0.2, 1200.0, 2.0])


def _tracker(op_predict_max):
    return SignatureTracker(SCALE, 30.0, 1.0, 4.0, 500.0, 5.0, 5.0, 0.2, 5.0, 5.0, False, op_predict_max, 0.9)


def _run(tr, fault_k, loads):
    """Steady running (mode LOAD) with load steps; egt_offset = mismatch 0.3 K/kW * load + a fault of
    fault_k K ramping in over 3 s from t = 100 s, while the load steps at t = 101 s."""
    out = []
    for k in range(int(140 / 0.02)):
        t = k * 0.02
        load = next(L for t0, L in reversed(loads) if t >= t0)
        x = np.zeros(N_STATE)
        x[5] = 0.3 * load + fault_k * min(max((t - 100.0) / 3.0, 0.0), 1.0)
        u = np.array([4.0, 50500.0, 60.0, load, 10.0, 0.0, 288.15, 101.325, -1.0])
        out.append(tr.step(t, 0.02, x, u, 1.0)[0])        # not yet detected: P(healthy) high
    return np.array(out)


LOADS = [(0.0, 20.0), (30.0, 60.0), (60.0, 30.0), (101.0, 55.0)]   # the last step within the seen range


def test_fault_across_a_load_step_is_kept_with_the_operating_point_reference():
    kept = _run(_tracker(7.0), 36.0, LOADS)
    absorbed = _run(_tracker(0.0), 36.0, LOADS)
    k = int(106.0 / 0.02)                         # just after the hold of the step at 101 s
    assert kept[k] > 1.7                          # ~36 K / 18 K: the fault at (nearly) full size
    assert absorbed[k] < 0.5 * kept[k]            # the fast reference took most of it


def test_healthy_mismatch_that_moves_with_the_load_is_predicted():
    sig = _run(_tracker(7.0), 0.0, LOADS)
    t = np.arange(len(sig)) * 0.02
    after = (t > 105.5)                           # after the hold of the last step
    assert np.abs(sig[after]).max() < 0.05


def test_a_step_outside_the_seen_range_falls_back_to_following():
    # only one load level seen before the step: the change cannot be predicted, so it is absorbed
    sig = _run(_tracker(7.0), 0.0, [(0.0, 20.0), (101.0, 80.0)])
    t = np.arange(len(sig)) * 0.02
    assert np.abs(sig[t > 110.0]).max() < 0.1


def _steady(tr, eta_of_t, cmd_of_t, n_s=60.0, load_of_t=lambda t: 30.0, x_extra=None):
    """Steady LOAD running; fuel_metering follows eta_of_t, FuelCommand cmd_of_t; other health parameters 0
    unless x_extra(t) gives them."""
    out = []
    for k in range(int(n_s / 0.02)):
        t = k * 0.02
        x = np.zeros(N_STATE)
        x[7] = eta_of_t(t)
        if x_extra is not None:
            x[5:] += x_extra(t)
        u = np.array([4.0, 50500.0, cmd_of_t(t), load_of_t(t), 0.0, 0.0, 288.15, 101.325, -1.0])
        out.append(tr.step(t, 0.02, x, u, 1.0).copy())
    return np.array(out)


def _quantised_tracker(res):
    return SignatureTracker(SCALE, 30.0, 1.0, 4.0, 500.0, 5.0, 5.0, 0.2, 5.0, 5.0, False, 7.0, 0.9, res)


def test_a_fuel_command_crossing_one_quantisation_step_is_no_fuel_signature():
    # the governor's true command drifts from 51.24 to 51.26 %; the DBC's 0.5 % steps report 51.0 then
    # 51.5, so eta = W / (w1 cmd_q) - 1 jumps from +0.0047 to -0.0051 with no fault (soak cycle 1237)
    cmd = lambda t: 51.0 if t < 30.0 else 51.5
    eta = lambda t: 51.25 / cmd(t) - 1.0
    quantised = _steady(_quantised_tracker(0.5), eta, cmd)[:, 2]
    raw = _steady(_quantised_tracker(0.0), eta, cmd)[:, 2]
    t = np.arange(len(raw)) * 0.02
    assert raw[(t > 31.0) & (t < 40.0)].min() < -0.4          # without the dead zone: a fuel signature
    assert np.abs(quantised).max() < 0.01                      # one step's worth is no fault


def test_a_fuel_metering_fault_still_shows_past_the_quantisation_dead_zone():
    # a 4 % metering error (the smallest incipient one) at 51 %: 2 signature units, less 0.49
    cmd = lambda t: 51.0
    eta = lambda t: 0.04 * min(max((t - 30.0) / 2.0, 0.0), 1.0)
    sig = _steady(_quantised_tracker(0.5), eta, cmd)[:, 2]
    t = np.arange(len(sig)) * 0.02
    assert sig[(t > 32.2) & (t < 34.0)].min() > 1.3   # (the reference then learns it: P(healthy) = 1 here)


def test_a_load_step_leaves_the_speed_scheduled_references_slow():
    # an oil-pressure fault ramping in during a load step's hold: with the per-component hold time
    # constants the oil reference keeps following slowly, so the fault is not absorbed by the hold
    def run(tau_hold):
        tr = SignatureTracker(SCALE, 30.0, 1.0, 4.0, 500.0, 5.0, 5.0, 0.2, 5.0, 5.0, False, 0.0, 0.9, 0.0,
                              tau_hold)
        oil = lambda t: np.array([0.0, -40.0 * min(max((t - 40.0) / 3.0, 0.0), 1.0), 0, 0, 0, 0])
        return _steady(tr, lambda t: 0.0, lambda t: 50.0, load_of_t=lambda t: 30.0 if t < 40.0 else 60.0,
                       x_extra=oil)[:, 1]
    slow = run([1.0, 30.0, 1.0, 30.0, 1.0, 1.0, 1.0])
    fast = run([1.0] * 7)
    k = int(45.0 / 0.02)                               # just after the hold of the step at 40 s
    assert slow[k] < -1.2                              # -40 kPa / 28 kPa, minus the slow reference's share
    assert fast[k] > -0.3                              # the hold absorbed it


def _fuel_run(lookback_s, fault_kgh=0.0, p_healthy_after=1.0):
    """Steady LOAD at 30 kW, a step to 60 kW at t = 40 s that the fuel flow answers 40 ms before APU_Control
    reports it (W rises by 0.4 kg/h per kW with a 0.3 s lag from t = 40.0), and a fuel excess of fault_kgh
    from t = 30 s after which P(healthy) is p_healthy_after (a fault being detected freezes the reference)."""
    tr = SignatureTracker(SCALE, 30.0, 1.0, 6.0, 500.0, 5.0, 5.0, 0.2, 5.0, 5.0, False, 0.0, 0.9, 0.0,
                          [0.5, 30.0, 30.0, 30.0, 0.5, 0.5, 0.5], lookback_s)
    out = []
    for k in range(int(60.0 / 0.02)):
        t = k * 0.02
        w = 100.0 + 0.4 * 30.0 + (0.4 * 30.0 * (1.0 - np.exp(-(t - 40.0) / 0.3)) if t >= 40.0 else 0.0)
        w += fault_kgh if t >= 30.0 else 0.0
        load = 60.0 if t >= 40.04 else 30.0
        x = np.zeros(N_STATE)
        x[3] = w
        u = np.array([4.0, 50500.0, 50.0, load, 0.0, 0.0, 288.15, 101.325, -1.0])
        out.append(tr.step(t, 0.02, x, u, 1.0 if t < 31.0 else p_healthy_after)[-1])
    return np.arange(len(out)) * 0.02, np.array(out)


def test_a_fault_s_fuel_excess_is_carried_across_a_load_step_while_the_reference_is_frozen():
    t, fx = _fuel_run(0.25, fault_kgh=3.0, p_healthy_after=0.0)
    assert fx[(t > 33.0) & (t < 40.0)].min() > 1.3            # 3 kg/h / 2 kg/h
    after = fx[(t > 41.0) & (t < 60.0)]
    assert np.abs(after - 1.5).max() < 0.2                     # kept, and the step's 12 kg/h is not a fault


def test_the_fuel_carried_over_a_step_is_from_before_the_governor_answered():
    t, late = _fuel_run(0.0)
    t, early = _fuel_run(0.25)
    hold = (t > 40.5) & (t < 46.0)
    assert late[hold].min() > 0.5                              # the carry took the first kg/h of the step
    assert np.abs(early[hold]).max() < 0.05


def test_each_step_returns_a_new_float64_signature_that_later_steps_leave_alone():
    # the step records keep the returned arrays; the tracker works on lists and hands out arrays
    tr = _tracker(7.0)
    assert tr.reference is None
    kept = []
    for k in range(400):
        x = np.zeros(N_STATE)
        x[5:] = 0.01 * k
        u = [4.0, 50500.0, 50.0, 30.0 if k < 300 else 60.0, 0.0, 0.0, 288.15, 101.325, -1.0]
        s = tr.step(k * 0.02, 0.02, x, u, 1.0)
        assert type(s) is np.ndarray and s.dtype == np.float64 and s.shape == (7,)
        assert tr.signature is s
        kept.append((s, s.copy()))
    assert all(a is not b for (a, _), (b, _) in zip(kept, kept[1:]))
    assert all(np.array_equal(s, c) for s, c in kept)
    ref = tr.reference
    assert type(ref) is np.ndarray and ref.dtype == np.float64 and ref.shape == (7,)
    assert ref[4] == 0.0                                  # accel_deficit's reference is 0
