"""Calibration recovers the model's coefficients from healthy synthetic runs of a known model."""

import numpy as np

from gateway.estimation.calibrate import calibrate, noise_sigmas
from gateway.estimation.model import ApuModel, ModelParams
from gateway.records import MeasurementVector

TRUE = ModelParams(tau_n=1.2, tau_t=2.0, tau_p=0.4, tau_w=0.3, tau_v=0.5, w0=2.0, w1=1.8, e0=40.0, e1=4.0,
                   p0=10.0, p1=30.0, p2=300.0, v0=0.2, v2=3.5)
SIG = np.array([820.0, 12.4, 18.7, 1.5, 0.25])


def _run(seed):
    model = ApuModel(TRUE)
    rng = np.random.default_rng(seed)
    plan = [(1, 10100, 20, 0, 8), (1, 15150, 25, 0, 8), (3, 35100, 35, 0, 12), (3, 43800, 45, 0, 12),
            (4, 50500, 55, 40, 12), (4, 50500, 65, 90, 12), (4, 48000, 60, 60, 12)]
    t, out = 0.0, []
    u = np.array([1.0, 10100, 20, 0, 0, 1, 288.15 + rng.uniform(-10, 10), 101.325 - rng.uniform(0, 5)])
    x = model.steady_state(u)
    for mode, sp, cmd, load, dur in plan:
        u = u.copy()
        u[0], u[1], u[2], u[3] = mode, sp, cmd + rng.uniform(-3, 3), load
        for _ in range(int(dur / 0.02)):
            t += 0.02
            x = model.f(x, u, 0.02)
            y = model.h(x) + rng.normal(0, SIG)
            out.append(MeasurementVector.from_arrays(t, y, np.ones(5, bool), u, np.ones(8, bool)))
    return out


def test_calibration_recovers_schedules_and_time_constants():
    runs = [_run(s) for s in range(4)]
    p = calibrate(runs)
    assert abs(p.w1 - TRUE.w1) / TRUE.w1 < 0.02
    model, true = ApuModel(p), ApuModel(TRUE)
    for u in ([3.0, 35100, 35, 0, 0, 0, 288.15, 101.3], [4.0, 50500, 60, 60, 0, 0, 300.0, 98.0]):
        u = np.array(u)
        np.testing.assert_allclose(model.steady_state(u)[1:5], true.steady_state(u)[1:5], rtol=0.02, atol=0.1)
    for k in ("tau_t", "tau_p", "tau_w", "tau_v", "tau_n"):
        assert abs(getattr(p, k) / getattr(TRUE, k) - 1) < 0.35, k


def test_noise_sigmas_from_first_differences():
    s = noise_sigmas([_run(9)])
    np.testing.assert_allclose(s, SIG, rtol=0.15)
