"""SignatureTracker: the operating-point model of the healthy reference keeps a fault whose ramp overlaps
a load step, where the fast-following reference absorbs it; a healthy unit's mismatch that moves with the
load is predicted, not shown as a fault."""

import numpy as np

from gateway.diagnosis.signature import SignatureTracker
from gateway.estimation.model import N_STATE

SCALE = np.array([18.0, 28.0, 0.02, 0.375, 0.2, 1200.0])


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
