"""Likelihoods against scipy; the recursive posterior on synthetic signature sequences."""

import numpy as np
import pytest
from scipy.special import logsumexp as sp_logsumexp
from scipy.stats import multivariate_normal

from gateway.config import load_config
from gateway.contract import HYPOTHESES
from gateway.diagnosis.baselines import LiteralBayesBaseline
from gateway.diagnosis.classifier import RecursiveClassifier, logsumexp, transition_matrix
from gateway.diagnosis.diagnoser import build_classifier, build_likelihood
from gateway.diagnosis.signature import SIGNATURE_NAMES

H = {h: i for i, h in enumerate(HYPOTHESES)}
S = {s: i for i, s in enumerate(SIGNATURE_NAMES)}
D = len(SIGNATURE_NAMES)


@pytest.fixture(scope="module")
def cfg():
    return load_config()


def test_component_and_mixture_loglik_equal_scipy(cfg):
    lik = build_likelihood(cfg["classifier"])
    rng = np.random.default_rng(0)
    for _ in range(50):
        s = rng.normal(0, 1.5, D)
        comp = lik.component_logpdf(s)
        ref = np.array([multivariate_normal.logpdf(s, mean=lik.means[c], cov=lik.covs[c])
                        for c in range(len(lik.means))])
        np.testing.assert_allclose(comp, ref, rtol=1e-9, atol=1e-9)
        ll = lik.loglik(s)
        for h in range(len(HYPOTHESES)):
            cs = np.flatnonzero(lik.owner == h)
            expect = sp_logsumexp(ref[cs] + np.log(lik.weights[cs]))
            assert ll[h] == pytest.approx(expect, rel=1e-9, abs=1e-9)


def test_logsumexp_equals_scipy():
    a = np.array([-1000.0, -3.0, 2.5, -np.inf, 700.0])
    assert logsumexp(a) == pytest.approx(sp_logsumexp(a), rel=1e-12)


def test_transition_matrix_is_row_stochastic():
    M = transition_matrix(8, 0.02, 0.001, 0.01, 0.01)
    np.testing.assert_allclose(M.sum(axis=1), 1.0, rtol=0, atol=1e-15)
    assert (M >= 0).all() and M[0, 0] > 0.9999


def _signature(fault=None, size=1.5, rng=None, sigma=0.1):
    s = rng.normal(0, sigma, D)
    if fault == "egt_overtemp":                 # the governor's extra fuel comes with the EGT excess
        s[S["egt_offset"]] += size
        s[S["fuel_excess"]] += load_config()["classifier"]["overtemp_fuel_coupling"] * size
    elif fault == "egt_sensor":                 # the reading alone
        s[S["egt_offset"]] += size
    elif fault == "oil_pressure_drop":
        s[S["oil_offset"]] -= size
    elif fault == "high_vibration":
        s[S["vib_excess"]] += size
    elif fault == "weird":                      # not in the catalogue: two unrelated parameters, large
        s[S["oil_offset"]] += 3 * size
        s[S["vib_excess"]] -= 3 * size
        s[S["speed_offset"]] += 3 * size
    return s


def _run(clf, seq):
    out = []
    for s in seq:
        out.append(clf.step(s).copy())
    return np.array(out)


@pytest.mark.parametrize("fault", ["egt_overtemp", "oil_pressure_drop", "high_vibration"])
def test_right_posterior_passes_beta_within_bounded_steps_after_onset(cfg, fault):
    rng = np.random.default_rng(1)
    clf = build_classifier(cfg)
    healthy = [_signature(None, rng=rng) for _ in range(1500)]
    faulty = [_signature(fault, rng=rng) for _ in range(300)]
    post = _run(clf, healthy + faulty)
    assert post[:1500, 0].min() > 0.95                       # no false alarm before onset
    after = post[1500:, H[fault]]
    k = int(np.argmax(after >= 0.95))
    assert after[k] >= 0.95 and k <= 100                     # within 100 steps (2 s at 50 Hz)
    assert post[-1, H[fault]] > 0.95


@pytest.mark.parametrize("size", [1.0, 1.5, 3.0])
def test_an_egt_rise_without_the_fuel_is_a_sensor_fault_and_with_it_an_overtemp(cfg, size):
    rng = np.random.default_rng(5)
    for fault, expect in (("egt_sensor", "sensor_fault"), ("egt_overtemp", "egt_overtemp")):
        clf = build_classifier(cfg)
        post = _run(clf, [_signature(None, rng=rng) for _ in range(300)]
                    + [_signature(fault, size=size, rng=rng) for _ in range(300)])
        assert int(np.argmax(post[-1])) == H[expect] and post[-1, H[expect]] > 0.9


def test_cleared_fault_lets_healthy_return(cfg):
    rng = np.random.default_rng(2)
    clf = build_classifier(cfg)
    seq = ([_signature(None, rng=rng) for _ in range(200)] + [_signature("egt_overtemp", rng=rng) for _ in range(2000)]
           + [_signature(None, rng=rng) for _ in range(1000)])
    post = _run(clf, seq)
    assert post[2199, H["egt_overtemp"]] > 0.99
    back = post[2200:, 0]
    assert back.max() > 0.95 and int(np.argmax(back > 0.95)) < 300


def test_literal_eq10_saturates_where_the_hmm_form_does_not(cfg):
    rng = np.random.default_rng(3)
    seq = [_signature(None, rng=rng) for _ in range(3000)] + [_signature("egt_overtemp", rng=rng) for _ in range(500)]
    hmm = build_classifier(cfg)
    literal = LiteralBayesBaseline.__new__(LiteralBayesBaseline)   # its recursion only, on the same likelihood
    literal.diag = type("D", (), {"classifier": hmm})()
    literal.posterior = hmm.prior.copy()
    lit_post, hmm_post = [], []
    for s in seq:
        lit_post.append(literal.update(s).copy())
    hmm2 = build_classifier(cfg)
    hmm_post = _run(hmm2, seq)
    lit_post = np.array(lit_post)
    assert lit_post[2999, H["egt_overtemp"]] == 0.0              # underflowed: saturated at healthy
    assert lit_post[-1, H["egt_overtemp"]] < 0.5                 # and never recovers
    assert hmm_post[-1, H["egt_overtemp"]] > 0.95
    # also in the log domain without transitions (M = I, kappa = 1): far slower than the HMM
    lik = hmm.lik
    eye = RecursiveClassifier(lik, np.eye(len(HYPOTHESES)), hmm.prior, kappa=1.0, floor=0.0)
    eye_post = _run(eye, seq)
    k_hmm = int(np.argmax(hmm_post[3000:, H["egt_overtemp"]] > 0.95))
    passed = eye_post[3000:, H["egt_overtemp"]] > 0.95
    k_eye = int(np.argmax(passed)) if passed.any() else 10 ** 9
    assert k_eye > 2 * k_hmm


def test_literal_eq10_once_saturated_gives_what_multiplying_out_gives(cfg):
    """The literal baseline stops computing once saturated (one probability 1, the rest exactly 0);
    every step must still be what eq. 10 multiplied out gives, through a fault onset and through
    log-likelihoods that are large, underflow or are NaN."""
    import math
    rng = np.random.default_rng(8)
    lik = build_classifier(cfg).lik
    seq = [lik.loglik_list(_signature(None, rng=rng)) for _ in range(600)]
    seq += [lik.loglik_list(_signature("egt_overtemp", rng=rng)) for _ in range(300)]
    seq += [[700.0] * 8, [-800.0] * 8, [math.nan] * 8, [0.0, 700.0, 0, 0, 0, 0, 0, 0]]
    seq += [lik.loglik_list(_signature("high_vibration", rng=rng)) for _ in range(50)]
    literal = LiteralBayesBaseline(cfg)
    post = literal.posterior
    saturated_at = None
    for k, ll in enumerate(seq):
        p = [math.exp(a) * b for a, b in zip(ll, post)]
        total = sum(p)
        if total > 0 and math.isfinite(total):
            post = [v / total for v in p]
        step = type("Step", (), {"signature_loglik": ll})()
        got = literal.step_with(type("M", (), {"t": 0.02 * k})(), step)
        assert got.posterior == post and got.score == 1.0 - post[0], k
        want = "healthy" if got.score < literal.beta else HYPOTHESES[1 + post[1:].index(max(post[1:]))]
        assert got.decision == want
        if saturated_at is None and literal._saturated is not None:
            saturated_at = k
    assert saturated_at is not None and saturated_at < 600      # the shortcut was taken


def test_fault_outside_catalogue_ends_as_unknown(cfg):
    rng = np.random.default_rng(4)
    clf = build_classifier(cfg)
    seq = [_signature(None, rng=rng) for _ in range(300)] + [_signature("weird", rng=rng) for _ in range(500)]
    post = _run(clf, seq)
    assert int(np.argmax(post[-1])) == H["unknown"] and post[-1, H["unknown"]] > 0.95


def test_decisions_map_threshold_and_risk(cfg):
    clf = build_classifier(cfg)
    clf.posterior = np.array([0.03, 0.9, 0.0, 0.04, 0.0, 0.0, 0.03, 0.0])
    assert HYPOTHESES[clf.decide_map()] == "egt_overtemp"
    assert HYPOTHESES[clf.decide_threshold(0.95)] == "egt_overtemp"   # 1 - 0.03 >= 0.95
    assert HYPOTHESES[clf.decide_threshold(0.99)] == "healthy"
    assert HYPOTHESES[clf.decide_risk()] == "egt_overtemp"
    clf.posterior = np.array([0.6, 0.4, 0, 0, 0, 0, 0, 0.0])
    assert HYPOTHESES[clf.decide_map()] == "healthy"
    assert HYPOTHESES[clf.decide_risk()] == "egt_overtemp"     # a missed fault costs 20x a false alarm
