"""Recursive Bayesian fault classifier: Gaussian likelihoods (eq. 9) and an HMM forward step.

Likelihood (paper eq. 9), per mixture component c of hypothesis F_i::

    log N(s; mu_c, Sigma_c) = -1/2 (s - mu_c)^T Sigma_c^{-1} (s - mu_c) - 1/2 log|Sigma_c| - d/2 log(2 pi)
    log p(s | F_i)          = logsumexp_c ( log w_c + log N(s; mu_c, Sigma_c) )      (sum_c w_c = 1)

A fault whose sign or sensor is not known in advance (a sensor bias on any of five
sensors, up or down) is a mixture of such Gaussians; every other hypothesis has one
component. `unknown` has mean 0 and the healthy covariance inflated by `unknown_inflation`,
so a signature far from every catalogued one ends there instead of in a wrong fault.

Recursion (HMM forward step, log domain)::

    M[i, j]     = P(F_j at step k | F_i at step k-1)       rows sum to 1 (row-stochastic)
    log prior_k = log( M^T pi_{k-1} )
    log pi_k    = kappa log p(s_k | F) + log prior_k - logsumexp(...)

kappa (`likelihood_temper`, 0 < kappa <= 1) discounts successive signatures that are
correlated in time (the health estimates move slowly): kappa ~ 1 / (samples per
correlation time). With M = I and kappa = 1 this is exactly the paper's eq. 10,
P(F_i | r_1:k) ∝ p(r_k | F_i) P(F_i | r_1:k-1), which saturates: once P(healthy) is
~1 - 1e-300 a fault starting later needs as many steps to win as healthy had to build
up. The transition probabilities put a floor under every hypothesis, so the posterior
follows a fault that starts or clears mid-run.

Decisions: MAP (argmax pi); threshold (the MAP fault when 1 - pi_healthy >= beta, else
healthy); Bayes risk (argmin_j sum_i C[j, i] pi_i with C[j, i] the cost of deciding j
when i is true).
"""

from __future__ import annotations

import math
import operator

import numpy as np

from gateway.contract import HYPOTHESES

LOG_2PI = math.log(2.0 * math.pi)


def logsumexp(a: np.ndarray) -> float:
    """log sum exp(a) for a 1-D array, without scipy's per-call overhead."""
    m = a.max()
    if not np.isfinite(m):
        return float(m)
    return float(m + math.log(np.exp(a - m).sum()))


class GaussianMixtureLikelihood:
    """log p(s | F_i) for every hypothesis, from stacked components (precomputed factors)."""

    def __init__(self, means: np.ndarray, covs: np.ndarray, weights: np.ndarray, owner: np.ndarray,
                 n_hyp: int):
        order = np.argsort(np.asarray(owner), kind="stable")   # components grouped by hypothesis
        self.means = np.asarray(means, float)[order]           # (C, d)
        self.covs = np.asarray(covs, float)[order]             # (C, d, d)
        self.weights = np.asarray(weights, float)[order]       # (C,)
        self.owner = np.asarray(owner, int)[order]             # (C,) hypothesis index
        self.n_hyp = n_hyp
        C, d = self.means.shape
        self.d = d
        counts = np.bincount(self.owner, minlength=n_hyp)
        if (counts == 0).any():
            raise ValueError("every hypothesis needs at least one component")
        L = np.linalg.cholesky(self.covs)
        self.Linv = np.linalg.inv(L)                           # (C, d, d): z = Linv (s - mu)
        logdet = 2.0 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1)
        self.const = np.log(self.weights) - 0.5 * logdet - 0.5 * d * LOG_2PI   # (C,)
        # hot path: every component's log density as one quadratic form in s1 = [s, 1]:
        #   log w_c + log N(s; mu_c, Sigma_c) = s1^T W_c s1,  Lam_c = Sigma_c^-1,
        #   W_c = [[-Lam_c / 2, Lam_c mu_c / 2], [mu_c^T Lam_c / 2, const_c - mu_c^T Lam_c mu_c / 2]]
        # computed for all c at once as s1^T (s1^T W) with W stacked (d+1, (d+1) C): two products
        Lam = np.linalg.inv(self.covs)
        W = np.zeros((d + 1, d + 1, C))
        for c in range(C):
            lm = Lam[c] @ self.means[c]
            W[:d, :d, c] = -0.5 * Lam[c]
            W[:d, d, c] = W[d, :d, c] = 0.5 * lm
            W[d, d, c] = self.const[c] - 0.5 * self.means[c] @ lm
        self._W = W.reshape(d + 1, (d + 1) * C)
        self._s1 = np.ones(d + 1)
        self._starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        self._first = [int(a) for a in self._starts]                          # a hypothesis' 1st component
        self._pick_first = operator.itemgetter(*self._first) if n_hyp > 1 else (lambda g: (g[self._first[0]],))
        self._multi = [(h, int(a), int(a + k)) for h, (a, k) in enumerate(zip(self._starts, counts)) if k > 1]
        self._C = C

    def component_logpdf(self, s: np.ndarray) -> np.ndarray:
        """log N(s; mu_c, Sigma_c) for every component c (without the weight)."""
        z = np.einsum("cij,cj->ci", self.Linv, s - self.means)
        return self.const - np.log(self.weights) - 0.5 * np.einsum("ci,ci->c", z, z)

    def loglik_list(self, s: np.ndarray) -> list[float]:
        """log p(s | F_i) per hypothesis as a list: logsumexp over its components, max-shifted
        (plain Python over the 18 component values: cheaper than numpy's reduceat calls)."""
        s1 = self._s1
        s1[:-1] = s
        g = np.dot(s1, np.dot(s1, self._W).reshape(self.d + 1, self._C)).tolist()   # s1^T W_c s1, all c
        out = list(self._pick_first(g))
        exp, log = math.exp, math.log
        for h, a, b in self._multi:
            if b - a == 2:                            # two components: log(e^u + e^v) = max + log1p(e^-|u-v|)
                u, v = g[a], g[a + 1]
                out[h] = u + math.log1p(exp(v - u)) if u >= v else v + math.log1p(exp(u - v))
            else:
                part = g[a:b]
                m = max(part)
                out[h] = m + log(sum([exp(v - m) for v in part]))
        return out

    def loglik(self, s: np.ndarray) -> np.ndarray:
        """log p(s | F_i), (H,): per hypothesis, logsumexp over its components (max-shifted)."""
        return np.array(self.loglik_list(s))


def transition_matrix(n_hyp: int, dt: float, onset_rate: float, clear_rate: float,
                      switch_rate: float) -> np.ndarray:
    """Row-stochastic M for one step of dt seconds (hypothesis 0 = healthy).

    M[0, j]  = p_onset / (n-1)   healthy -> each other hypothesis, p_onset = 1 - exp(-onset_rate dt)
    M[i, 0]  = p_clear           fault -> healthy,                 p_clear = 1 - exp(-clear_rate dt)
    M[i, j]  = p_switch / (n-2)  fault -> another fault
    diagonal = 1 - the rest of its row.
    """
    p_on = 1.0 - math.exp(-onset_rate * dt)
    p_cl = 1.0 - math.exp(-clear_rate * dt)
    p_sw = 1.0 - math.exp(-switch_rate * dt)
    M = np.zeros((n_hyp, n_hyp))
    M[0, 1:] = p_on / (n_hyp - 1)
    for i in range(1, n_hyp):
        M[i, 0] = p_cl
        others = [j for j in range(1, n_hyp) if j != i]
        M[i, others] = p_sw / len(others)
    M[np.arange(n_hyp), np.arange(n_hyp)] = 0.0
    M[np.arange(n_hyp), np.arange(n_hyp)] = 1.0 - M.sum(axis=1)
    return M


def decide_threshold(p: list[float], beta: float) -> int:
    """The MAP non-healthy hypothesis when 1 - p[0] >= beta, else 0 (healthy); of the largest, the first."""
    return p.index(max(p[1:]), 1) if 1.0 - p[0] >= beta else 0


def decide_risk(cost: np.ndarray, p) -> int:
    """argmin_j sum_i C[j, i] p_i (C[j, i]: cost of deciding j when i is true)."""
    return int(np.argmin(cost @ np.asarray(p, float)))


class RecursiveClassifier:
    """pi_k ∝ L_k^kappa ⊙ (M^T pi_{k-1}), in the log domain; decisions by MAP, threshold, risk."""

    def __init__(self, likelihood: GaussianMixtureLikelihood, M: np.ndarray, prior: np.ndarray,
                 kappa: float = 1.0, cost: np.ndarray | None = None, floor: float = 1e-12):
        self.lik = likelihood
        self.M = np.asarray(M, float)
        self.MT = np.ascontiguousarray(self.M.T)
        self.prior = np.asarray(prior, float) / np.sum(prior)
        self.kappa = float(kappa)
        self.floor = float(floor)
        n = len(self.prior)
        self.cost = np.asarray(cost, float) if cost is not None else 1.0 - np.eye(n)
        self.reset()

    def reset(self) -> None:
        self.posterior = self.prior.copy()
        self._ll = [0.0] * len(self.prior)

    @property
    def posterior(self) -> np.ndarray:
        """pi_k as an array; `posterior_list` holds the same values as a list (do not modify either).
        Assigning it sets both."""
        return self._posterior

    @posterior.setter
    def posterior(self, value) -> None:
        self._posterior = np.asarray(value, float)
        self.posterior_list = self._posterior.tolist()

    def step(self, s: np.ndarray, extra_loglik: np.ndarray | None = None) -> np.ndarray:
        """One forward step with signature s (and optional extra log-likelihood terms)."""
        ll = self.lik.loglik_list(s)
        if extra_loglik is not None:
            ll = [a + b for a, b in zip(ll, extra_loglik.tolist())]
        return self._forward(ll)

    def step_loglik(self, ll: np.ndarray) -> np.ndarray:
        """Forward step from given log-likelihoods log p(s_k | F_i) (H,).

        pi_k = w ⊙ pred / sum(w ⊙ pred), w = exp(kappa (ll - max ll)), pred = max(M^T pi_{k-1}, floor):
        the log domain's shift by the largest log-likelihood, so no likelihood under- or overflows.
        """
        return self._forward(ll if type(ll) is list else np.asarray(ll, float).tolist())

    def _forward(self, ll: list) -> np.ndarray:
        """step_loglik on a list (8 hypotheses: plain Python but the one product M^T pi)."""
        self._ll = ll
        pred = np.dot(self.MT, self._posterior).tolist()
        m = max(ll)
        k, fl, exp = self.kappa, self.floor, math.exp
        # max(pred, floor) keeps every hypothesis reachable; far below any decision level
        p = [exp(k * (a - m)) * (b if b > fl else fl) for a, b in zip(ll, pred)]
        tot = sum(p)
        post_l = [v / tot for v in p]                # (IEEE division: what numpy's post /= tot gives)
        post = np.array(post_l)
        self._posterior, self.posterior_list = post, post_l      # the setter's two, without tolist
        return post

    @property
    def loglik(self) -> np.ndarray:
        """log p(s_k | F_i) of the last step."""
        return np.array(self._ll)

    @property
    def log_posterior(self) -> np.ndarray:
        with np.errstate(divide="ignore"):
            return np.log(self.posterior)

    # -- decisions ------------------------------------------------------------------------------
    def decide_map(self) -> int:
        return int(np.argmax(self.posterior))

    def decide_threshold(self, beta: float) -> int:
        """The MAP non-healthy hypothesis when 1 - pi_healthy >= beta, else 0 (healthy); of the
        largest, the first (as argmax). On the list: the Diagnoser decides by it every step."""
        return decide_threshold(self.posterior_list, beta)

    def decide_risk(self) -> int:
        """argmin_j sum_i C[j, i] pi_i (C[j, i]: cost of deciding j when i is true)."""
        return decide_risk(self.cost, self.posterior)


__all__ = ["GaussianMixtureLikelihood", "RecursiveClassifier", "decide_threshold", "decide_risk", "transition_matrix", "logsumexp", "HYPOTHESES"]
