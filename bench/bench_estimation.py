"""EKF and classifier step times against filterpy's EKF and scipy's logpdf/logsumexp on the same model.

    ekf_step_us          gateway.estimation.ekf.Ekf.step (predict + gated partial update + NIS)
    ekf_step_filterpy_us filterpy ExtendedKalmanFilter: predict overridden (x = f(x), F = Jacobian) + update
    classifier_step_us   likelihoods of all hypotheses + HMM forward step
    classifier_step_scipy_us  scipy.stats.multivariate_normal.logpdf per component + scipy.special.logsumexp
    diagnoser_step_us    the whole Diagnoser.step (EKF, signature, classifier, alarms, DiagnosisStep)
Median of repeated batches; the results of the two sides are checked equal before timing.
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path as _Path

sys.path.insert(0, str(_Path(__file__).resolve().parent.parent))
from bench.figure import Figure  # noqa: E402
import time

import numpy as np


def _rows(model, n, rng):
    u = np.array([4.0, 50500.0, 60.0, 60.0, 10.0, 0.0, 288.15, 101.325])
    x = model.steady_state(u)
    sig = np.array([820.0, 12.4, 18.7, 1.5, 0.25])
    rows = []
    for k in range(n):
        x = model.f(x, u, 0.02)
        valid = rng.random(5) > 0.05
        rows.append((0.02 * (k + 1), model.h(x) + rng.normal(0, sig), valid, u))
    return rows


def _median_us(fn, items, repeats):
    per = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for it in items:
            fn(it)
        per.append((time.perf_counter() - t0) / len(items) * 1e6)
    return statistics.median(per)


def run(quick: bool = False):
    from filterpy.kalman import ExtendedKalmanFilter
    from scipy.special import logsumexp
    from scipy.stats import multivariate_normal

    from gateway.config import load_config
    from gateway.diagnosis import Diagnoser
    from gateway.diagnosis.diagnoser import build_classifier, build_ekf
    from gateway.estimation.model import N_STATE
    from gateway.records import MeasurementVector

    cfg = load_config()
    n = 300 if quick else 2000
    repeats = 3 if quick else 7
    rng = np.random.default_rng(0)
    ekf = build_ekf(cfg)
    model = ekf.model
    rows = _rows(model, n, rng)
    ekf.gate_sigma = 1e12
    ekf.x = model.steady_state(rows[0][3])
    ekf.t = 0.0
    fp = ExtendedKalmanFilter(dim_x=N_STATE, dim_z=5)
    fp.x = ekf.x.reshape(-1, 1).copy()
    fp.P = ekf.P.copy()
    R = ekf.R.copy()
    q = ekf.q_density

    def fp_step(row):
        t, y, valid, u = row
        dt = 0.02
        fp.F = model.jacobian_f(fp.x.ravel(), u, dt)
        fp.Q = np.diag(q * dt)
        fp.x = model.f(fp.x.ravel(), u, dt).reshape(-1, 1)
        fp.P = fp.F @ fp.P @ fp.F.T + fp.Q
        idx = np.flatnonzero(valid)
        H = model.H[idx]
        fp.update(y[idx].reshape(-1, 1), HJacobian=lambda x: H, Hx=lambda x: H @ x, R=R[np.ix_(idx, idx)])

    def ekf_step(row):
        t, y, valid, u = row
        ekf.step(t, y, valid, u)

    for row in rows[:50]:                       # equal results before timing
        ekf_step(row)
        fp_step(row)
    assert np.allclose(ekf.x, fp.x.ravel(), rtol=1e-9), "EKF and filterpy disagree"
    # timing: each side runs the same rows again (state carries on; cost per step is what counts)
    ekf_us = _median_us(ekf_step, rows, repeats)
    fp_us = _median_us(fp_step, rows, max(1, repeats // 2))

    clf = build_classifier(cfg)
    lik = clf.lik
    sigs = [rng.normal(0, 0.5, lik.d) for _ in range(n)]
    owner = lik.owner
    logw = np.log(lik.weights)
    post_ref = clf.prior.copy()

    def scipy_step(s):
        nonlocal post_ref
        comp = np.array([multivariate_normal.logpdf(s, mean=lik.means[c], cov=lik.covs[c])
                         for c in range(len(owner))]) + logw
        ll = np.array([logsumexp(comp[owner == h]) for h in range(lik.n_hyp)])
        a = clf.kappa * ll + np.log(np.maximum(clf.MT @ post_ref, clf.floor))
        post_ref = np.exp(a - logsumexp(a))

    for s in sigs[:20]:
        clf.step(s)
        scipy_step(s)
    assert np.allclose(clf.posterior, post_ref, rtol=1e-9, atol=1e-12), "classifier and scipy disagree"
    clf_us = _median_us(clf.step, sigs, repeats)
    sp_us = _median_us(scipy_step, sigs[: max(50, n // 10)], 1)

    d = Diagnoser(cfg)
    vecs = [MeasurementVector.from_arrays(t, y, v, u, np.ones(8, bool)) for t, y, v, u in rows]
    diag_us = _median_us(d.step, vecs, 1 if quick else 3)
    return [
        Figure("ekf_step_us", ekf_us, "ekf_step_filterpy_us", fp_us, f"{N_STATE} states, 5 channels, ~5% missing"),
        Figure("classifier_step_us", clf_us, "classifier_step_scipy_us", sp_us,
               f"{len(owner)} Gaussian components, {lik.n_hyp} hypotheses"),
        Figure("ekf_plus_classifier_step_us", ekf_us + clf_us, "filterpy_plus_scipy_step_us", fp_us + sp_us,
               "target <= 25 us and >= 10x faster"),
        Figure("diagnoser_step_us", diag_us, None, None, "whole Diagnoser.step incl. signature, alarms, outputs"),
    ]
