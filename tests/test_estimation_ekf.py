"""The EKF against filterpy's ExtendedKalmanFilter (the oracle), and the Jacobians against finite differences."""

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter

from gateway.config import load_config
from gateway.diagnosis.diagnoser import build_ekf
from gateway.estimation.model import N_STATE, ApuModel, ModelParams


def _profile(t):
    sp = 15150.0 if t < 4 else (35100.0 if t < 10 else 50500.0)
    mode = 1.0 if t < 4 else 3.0
    return np.array([mode, sp, 10 + 50 * (sp / 50500) ** 2, 40.0 if t > 10 else 0.0, 10.0, 0.0, 290.0, 100.0])


def _synthetic(model, n, rng, missing=0.25):
    x = model.steady_state(_profile(0.0))
    x[5] = 3.0
    sig = np.array([820.0, 12.4, 18.7, 1.5, 0.25])
    t, rows = 0.0, []
    for k in range(n):
        dt = 0.02 + rng.uniform(-0.004, 0.004)          # jittered timestamps
        t += dt
        u = _profile(t)
        x = model.f(x, u, dt)
        y = model.h(x) + rng.normal(0.0, sig)
        valid = rng.random(5) > missing
        if k % 97 == 0:
            valid[:] = False                            # whole vector missing: prediction only
        rows.append((t, dt, u, y, valid))
    return rows


def test_ekf_equals_filterpy_over_1000_steps_with_missing_measurements():
    cfg = load_config()
    ekf = build_ekf(cfg)
    ekf.gate_sigma = 1e12                                # gating off: filterpy has none
    model = ekf.model
    rows = _synthetic(model, 1000, np.random.default_rng(7))
    x0 = model.steady_state(rows[0][2])
    ekf.x = x0.copy()
    oracle = ExtendedKalmanFilter(dim_x=N_STATE, dim_z=5)
    oracle.x = x0.reshape(-1, 1).copy()
    oracle.P = ekf.P.copy()
    R = ekf.R.copy()
    ekf.t = 0.0
    n_partial = 0
    for t, dt, u, y, valid in rows:
        ekf.step(t, y, valid, u)
        # oracle: predict overridden (filterpy's predict is linear): x = f(x), F = Jacobian
        oracle.F = model.jacobian_f(oracle.x.ravel(), u, dt)
        oracle.Q = np.diag(ekf.q_density * dt)
        oracle.x = model.f(oracle.x.ravel(), u, dt).reshape(-1, 1)
        oracle.P = oracle.F @ oracle.P @ oracle.F.T + oracle.Q
        idx = np.flatnonzero(valid)
        if idx.size:
            n_partial += idx.size < 5
            H = model.H[idx]
            # z as a column (m, 1): a 1-D z turns filterpy's residual into an (m, m) array
            oracle.update(y[idx].reshape(-1, 1), HJacobian=lambda x, H=H: H,
                          Hx=lambda x, H=H: H @ x, R=R[np.ix_(idx, idx)])
        np.testing.assert_allclose(ekf.x, oracle.x.ravel(), rtol=1e-9, atol=1e-9 * 1e3)
        np.testing.assert_allclose(ekf.P, oracle.P, rtol=1e-9, atol=1e-9)
    assert n_partial > 500


@pytest.mark.parametrize("seed,mode,tau", [(0, None, None), (1, None, None), (2, 1.0, 20.0), (3, 6.0, None)])
def test_jacobian_f_equals_finite_differences(seed, mode, tau):
    model = ApuModel(ModelParams.from_config(load_config()["model"]))
    rng = np.random.default_rng(seed)
    u = _profile(rng.uniform(0, 20))
    if mode is not None:
        u[0] = mode                                   # start (with the start curve) / shutdown (spool-down)
    if tau is not None:
        u = np.append(u, tau)
    x = model.steady_state(u) * (1 + 0.05 * rng.standard_normal(N_STATE))
    x[5:] = [5.0, -3.0, 0.01, 0.1, 0.02, 100.0]
    dt = 0.02
    F = model.jacobian_f(x, u, dt)
    Fd = np.zeros_like(F)
    for j in range(N_STATE):
        h = 1e-6 * max(abs(x[j]), 1e-3)
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        Fd[:, j] = (model.f(xp, u, dt) - model.f(xm, u, dt)) / (2 * h)
    scale = np.maximum(np.abs(F), 1e-6 * np.abs(F).max())
    assert np.max(np.abs(F - Fd) / scale) < 1e-6


def test_jacobian_h_equals_finite_differences():
    model = ApuModel()
    x = model.steady_state(_profile(12.0))
    H = model.jacobian_h(x)
    for j in range(N_STATE):
        e = np.zeros(N_STATE)
        e[j] = 1.0
        np.testing.assert_allclose((model.h(x + e) - model.h(x - e)) / 2, H[:, j], rtol=1e-9, atol=1e-12)


def test_outlier_is_gated_and_does_not_drag_the_state():
    cfg = load_config()
    model = ApuModel(ModelParams.from_config(cfg["model"]))
    rows = _synthetic(model, 300, np.random.default_rng(3), missing=0.0)
    a, b = build_ekf(cfg), build_ekf(cfg)
    x0 = model.steady_state(rows[0][2])
    a.x, b.x, a.t, b.t = x0.copy(), x0.copy(), 0.0, 0.0
    for k, (t, dt, u, y, valid) in enumerate(rows):
        a.step(t, y, valid, u)
        y2 = y.copy()
        if k == 200:
            y2[1] += 400.0                                  # EMI spike on EGT
        b.step(t, y2, valid, u)
        if k == 200:
            assert b.gated[1] and not b.gated[[0, 2, 3, 4]].any()
            assert b.dof == 4
    assert abs(b.x[1] - a.x[1]) < 1.0


def test_gate_readmits_a_persistent_step():
    cfg = load_config()
    ekf = build_ekf(cfg)
    model = ekf.model
    u = _profile(12.0)
    ekf.x = model.steady_state(u)
    ekf.t = 0.0
    y = model.h(ekf.x)
    y[2] += 500.0                                           # a real, large, lasting step
    taken = []
    for k in range(40):
        ekf.step(0.02 * (k + 1), y, np.ones(5, bool), u)
        taken.append(not ekf.gated[2])
    assert not taken[0] and any(taken)


def test_nis_and_dof_reported():
    cfg = load_config()
    ekf = build_ekf(cfg)
    u = _profile(12.0)
    ekf.x = ekf.model.steady_state(u)
    ekf.t = 0.0
    y = ekf.model.h(ekf.x)
    ekf.step(0.02, y + np.array([100.0, 0, 0, 0, 0]), np.array([True, False, True, True, False]), u)
    assert ekf.dof == 3
    assert np.isnan(ekf.innovation[1]) and np.isnan(ekf.innovation[4])
    assert ekf.nis > 0


@pytest.mark.parametrize("valid", [[True] * 5, [True, False, True, True, False], [False, True, False, False, False]])
def test_nis_equals_the_innovation_form_with_the_prior_covariance(valid):
    """NIS = r_a^T S_a^-1 r_a with S_a = H_a P_pred H_a^T + R_a, computed here from P_pred directly."""
    cfg = load_config()
    rows = _synthetic(ApuModel(ModelParams.from_config(cfg["model"])), 60, np.random.default_rng(5), missing=0.0)
    ekf = build_ekf(cfg)
    ekf.x = ekf.model.steady_state(rows[0][2])
    ekf.t = 0.0
    valid = np.array(valid)
    idx = np.flatnonzero(valid)
    for t, dt, u, y, _ in rows:
        ekf.step(t, y, valid, u)
        H, R = ekf.H[idx], ekf.R[np.ix_(idx, idx)]
        r = y[idx] - H @ ekf.x_pred
        S = H @ ekf.P_pred @ H.T + R
        assert ekf.dof == idx.size
        np.testing.assert_allclose(ekf.innovation[idx], r, rtol=1e-12)
        np.testing.assert_allclose(ekf.nis, r @ np.linalg.solve(S, r), rtol=1e-8)
        # the gain, one column per accepted channel: P_pred H_a^T S_a^-1
        np.testing.assert_allclose(ekf.K, ekf.P_pred @ H.T @ np.linalg.inv(S), rtol=1e-7, atol=1e-12)


def test_fast_path_f_and_jacobian_equal_the_readable_ones():
    model = ApuModel(ModelParams.from_config(load_config()["model"]))
    rng = np.random.default_rng(11)
    for k in range(30):
        u = _profile(rng.uniform(0, 20))
        if k % 3 == 1:
            u = np.append(u, rng.uniform(0, 30))       # starting: start curve and deficit
        elif k % 3 == 2:
            u[0] = 6.0                                  # shutdown: spool-down
        x = model.steady_state(u) * (1 + 0.05 * rng.standard_normal(N_STATE))
        x[5:] = rng.normal(0, 0.05, 6) * [100, 100, 1, 1, 1, 1000]
        dt = rng.uniform(0.001, 0.5)
        F = np.eye(N_STATE)
        xf = model.f_and_jacobian(F, x, u, dt)
        np.testing.assert_allclose(xf, model.f(x, u, dt), rtol=1e-13, atol=1e-9)
        np.testing.assert_allclose(F, model.jacobian_f(x, u, dt), rtol=1e-13, atol=1e-15)
    # the decays are cached per dt: a repeated dt, and one that comes back, give the same results
    x = model.steady_state(_profile(12.0))
    for dt in (0.02, 0.02, 0.05, 0.02, 0.05, 0.05):
        F = np.eye(N_STATE)
        np.testing.assert_allclose(model.f_and_jacobian(F, x, _profile(12.0), dt), model.f(x, _profile(12.0), dt),
                                   rtol=1e-13, atol=1e-9)
        np.testing.assert_allclose(F, model.jacobian_f(x, _profile(12.0), dt), rtol=1e-13, atol=1e-15)


def test_a_stepped_filter_copies_and_pickles_and_carries_on_identically():
    """deepcopy (the reliability tests copy a warmed-up pipeline) and pickle (worker processes)
    of an EKF that has stepped: the copies continue with the same numbers as the original."""
    import copy
    import pickle
    ekf = build_ekf(load_config())
    u = _profile(12.0)
    ekf.x = ekf.model.steady_state(u)
    ekf.t = 0.0
    ekf.step(0.02, ekf.model.h(ekf.x), np.ones(5, bool), u)
    twins = [copy.deepcopy(ekf), pickle.loads(pickle.dumps(ekf))]
    for k in range(2, 30):
        for f in [ekf] + twins:
            f.step(0.02 * k, f.model.h(f.x) + [50.0, 2.0, 1.0, 0.1, 0.01], np.ones(5, bool), u)
    for f in twins:
        np.testing.assert_array_equal(f.x, ekf.x)
        np.testing.assert_array_equal(f.P, ekf.P)
        assert f.F is not ekf.F and not np.shares_memory(f.F, ekf.F)


def test_per_dt_caches_give_what_computing_afresh_gives():
    """Q_J(dt) and the lags' decays are kept per dt (bounded: jittered times make every dt new) and
    Q_J per q array: a filter stepped with them equals, bit for bit, one whose caches are emptied
    before every step, through recurring and jittered dt and switches of q."""
    from gateway.estimation.model import DT_CACHE_SIZE
    rng = np.random.default_rng(21)
    cached, fresh = build_ekf(load_config()), build_ekf(load_config())
    q_run, q_start = cached.q_density.copy(), cached.q_density * 4.0
    u = _profile(12.0)
    for f in (cached, fresh):
        f.x = f.model.steady_state(u)
        f.t = 0.0
    t, sizes = 0.0, []
    dts = [0.02 + 1e-15 * i for i in range(-3, 4)]       # recurring dt, as frame times give
    for k in range(600):
        t += dts[k % 7] if k < 300 else 0.02 + float(rng.uniform(-0.003, 0.003))   # then jittered
        q = q_run if (k // 50) % 2 == 0 else q_start
        y = cached.model.h(cached.x) + rng.normal(0.0, [300.0, 5.0, 5.0, 0.5, 0.1])
        fresh._Qj_of_dt.clear()
        fresh.model._decays.clear()
        for f in (cached, fresh):
            f.step(t, y, np.ones(5, bool), u, q)
        sizes.append((len(cached._Qj_of_dt), len(cached.model._decays)))
        np.testing.assert_array_equal(cached.x, fresh.x)
        np.testing.assert_array_equal(cached.P, fresh.P)
    assert max(s for s, _ in sizes[:300]) < 50            # 300 steps, a few dozen dt: the caches were hit
    assert max(max(s) for s in sizes) == DT_CACHE_SIZE        # jitter filled them up to the bound, no further
