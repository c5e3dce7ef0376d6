"""The threshold baseline against its docstring's definition, over random runs (hypothesis).

score_k = min(z_{k-n+1..k}) over the steady steps since the last non-steady one, z_j the largest
|y - nominal(u)| / sigma of a valid channel at step j (0 when none), the decision the fault of the
channel of that minimum's pair when score_k > threshold_sigma.
"""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.config import load_config
from gateway.contract import MEASURED_NAMES
from gateway.diagnosis.baselines import _CHANNEL_FAULT, ThresholdBaseline
from gateway.records import MeasurementVector

CFG = load_config()
U_STEADY = (4.0, 50500.0, 50.0, 40.0, 10.0, 0.0, 288.15, 101.325)     # LOAD
U_START = (1.0,) + U_STEADY[1:]

_step = st.tuples(
    st.booleans(),                                                           # a steady mode or not
    st.lists(st.floats(-8.0, 8.0), min_size=5, max_size=5),                  # deviation in sigmas
    st.lists(st.booleans(), min_size=5, max_size=5),                         # valid flags
    st.booleans())                                                           # one channel NaN


@settings(max_examples=60, deadline=None)
@given(st.lists(_step, min_size=1, max_size=120), st.integers(1, 30), st.floats(0.5, 6.0))
def test_threshold_score_is_the_min_of_the_last_n_largest_z(steps, persist, threshold):
    cfg = dict(CFG, baselines=dict(CFG["baselines"], threshold_persist_steps=persist, threshold_sigma=threshold))
    b = ThresholdBaseline(cfg)
    nominal = b.model.steady_state_fast(list(U_STEADY))
    sigma = [float(v) for v in CFG["ekf"]["r_sigma"]]
    pairs: list[tuple[float, int]] = []            # (z, channel) of the steady steps since the last other
    for k, (steady, dev, valid, nan) in enumerate(steps):
        y = [n + d * s for n, d, s in zip(nominal, dev, sigma)]
        if nan:
            y[k % 5] = math.nan
        m = MeasurementVector(0.02 * k, tuple(y), tuple(valid), U_STEADY if steady else U_START, (True,) * 8)
        got = b.step(m)
        if not steady:
            pairs = []
            assert (got.score, got.decision) == (0.0, "healthy")
            continue
        zs = [(abs(v - n) / s, j) for j, (v, ok, n, s) in enumerate(zip(y, valid, nominal, sigma))
              if ok and not math.isnan(v)]
        pairs.append(max(zs, key=lambda p: p[0], default=(0.0, 0)) if zs and max(zs)[0] > 0 else (0.0, 0))
        score, channel = min(pairs[-persist:])
        assert got.score == score
        assert got.decision == (_CHANNEL_FAULT[MEASURED_NAMES[channel]] if score > threshold else "healthy")
