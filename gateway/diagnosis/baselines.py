"""Baselines behind the Diagnoser's step interface, for the evaluation to run side by side.

Each has `step(m: MeasurementVector) -> BaselineStep(t, score, decision, posterior)`:
`score` is a per-step number (higher = more faulty) for a ROC over its threshold,
`decision` is "healthy" or a fault name at the configured threshold.

ThresholdBaseline     fixed thresholds on raw measurements (the paper's "traditional"): each
                      channel against its nominal value for the current inputs (the healthy
                      model's steady state), no filtering, in steady running only; an exceedance
                      must persist for threshold_persist_steps samples (as monitoring systems
                      debounce): z_k = max_i |y_i - s_i(u)| / sigma_i,
                      score = min(z_{k-n+1..k}), fault when score > threshold_sigma
LiteralBayesBaseline  the paper's eq. 10 read literally, P(F_i | r_1:k) ∝ p(r_k | F_i) P(F_i | r_1:k-1),
                      multiplied out in probabilities (no transition model, no tempering), on the same
                      signatures and likelihoods as the Diagnoser; score = 1 - P(healthy)
CusumBaseline         two-sided CUSUM per channel on the normalised innovations of a healthy-model EKF
                      (health parameters learned during the start and the first learn_s of steady
                      running, then frozen): g+ = max(0, g+ + z - k), g- = max(0, g- - z - k);
                      score = max over channels and sides, fault when score > h (steady running only)
NisChi2Baseline       chi-square test on the NIS of that filter summed over a sliding window of W steps:
                      score = Wilson-Hilferty z of sum NIS ~ chi2(sum dof), fault when z > z_alpha

A CusumBaseline and a NisChi2Baseline built one after the other on the same config dict (as the
evaluation builds them) share one healthy-model filter (_HealthyModelFilter.shared): it steps once
per measurement vector (`m is` the last one: the second caller reuses it), half the cost. A baseline
built when no unstepped filter of that config is free for it gets its own.
"""

from __future__ import annotations

import math
import weakref
from collections import deque
from dataclasses import dataclass

import numpy as np

from gateway.contract import HYPOTHESES, MEASURED_NAMES
from gateway.diagnosis.diagnoser import Diagnoser, build_ekf
from gateway.diagnosis.signature import STEADY_MODES
from gateway.estimation.model import HEALTH, ApuModel, ModelParams
from gateway.records import MeasurementVector


@dataclass(slots=True)
class BaselineStep:
    t: float
    score: float
    decision: str
    posterior: list | None = None


def _bconf(config: dict) -> dict:
    return config.get("baselines", {})


class ThresholdBaseline:
    name = "threshold"

    def __init__(self, config: dict):
        bc = _bconf(config)
        self.threshold = float(bc.get("threshold_sigma", 4.0))
        self.persist = int(bc.get("threshold_persist_steps", 25))
        self._window: deque = deque(maxlen=self.persist)   # the last `persist` (z, channel) pairs
        self.model = ApuModel(ModelParams.from_config(config["model"]))
        self._ul = [float(v) for v in config["ekf"]["u_default"]]     # the inputs, last valid held
        self._sigma = [float(v) for v in config["ekf"]["r_sigma"]]     # each channel's noise sigma
        self._nominal_key = None
        self._nominal: list = []

    def step(self, m: MeasurementVector) -> BaselineStep:
        y_in, ok_in, _, _ = m.lists()
        ul = self._ul = m.held_inputs(self._ul)
        if ul[0] not in STEADY_MODES:
            self._window.clear()
            return BaselineStep(m.t, 0.0, "healthy")          # fixed limits apply in steady running
        key = tuple(ul)
        if key != self._nominal_key:                           # inputs change rarely: one schedule per change
            self._nominal = self.model.steady_state_fast(ul)
            self._nominal_key = key
        best, i = 0.0, 0                     # the largest z = |y - nominal| / sigma of a valid channel
        for j, (y, ok, nominal, sigma) in enumerate(zip(y_in, ok_in, self._nominal, self._sigma)):
            z = abs(y - nominal) / sigma if ok else 0.0
            if z > best:                                               # NaN compares False: skipped
                best, i = z, j
        self._window.append((best, i))
        score, i = min(self._window)        # the largest z must persist over the last `persist` steps
        decision = _CHANNEL_FAULT[MEASURED_NAMES[i]] if score > self.threshold else "healthy"
        return BaselineStep(m.t, score, decision)


_CHANNEL_FAULT = {"rotor_speed": "hung_start", "egt": "egt_overtemp", "oil_pressure": "oil_pressure_drop",
                  "fuel_flow": "fuel_flow_anomaly", "vibration": "high_vibration"}


class LiteralBayesBaseline:
    """Eq. 10 with probabilities multiplied step by step (underflows to exactly 0: saturation).

    step(m) runs its own Diagnoser for the signatures; step_with(m, diagnosis_step) reuses the
    signature of the method's own step (same numbers, half the cost in an evaluation)."""

    name = "literal_bayes"

    def __init__(self, config: dict):
        self.diag = Diagnoser(config)                 # EKF + signatures shared in design, not in state
        self.beta = float(config["classifier"]["beta"])
        self.posterior = self.diag.classifier.prior.tolist()
        # Saturated: one probability is 1 and the rest exactly 0. Then every later update gives the
        # same list again (0 times a likelihood stays 0, x / x is exactly 1, and a likelihood that
        # under- or overflows leaves the posterior as it was), so it is not computed any more: the
        # literal rule saturates within seconds of a start, and stays so for the rest of the cycle
        self._saturated: tuple | None = None          # (score, decision) once saturated

    def step_with(self, m: MeasurementVector, d) -> BaselineStep:
        """From the method's own step of the same configuration: its signature's log-likelihoods
        (the same mixture's numbers) when the step carries them, else the signature itself."""
        if self._saturated is not None:
            score, decision = self._saturated
            return BaselineStep(m.t, score, decision, self.posterior)
        ll = getattr(d, "signature_loglik", None)
        post = self.update(d.signature) if ll is None else self.update_loglik(ll)
        score = 1.0 - post[0]
        if score >= self.beta:
            faults = post[1:]
            decision = HYPOTHESES[1 + faults.index(max(faults))]   # the first maximum, as argmax
        else:
            decision = "healthy"
        if post.count(0.0) == len(post) - 1:
            self._saturated = (score, decision)
        return BaselineStep(m.t, score, decision, post)     # never written in place: no copy

    def update(self, s: np.ndarray) -> list:
        """pi_k = p(s_k | F) pi_{k-1} / sum(...) in plain probabilities (a new list each step)."""
        return self.update_loglik(self.diag.classifier.lik.loglik_list(s))

    def update_loglik(self, ll: list) -> list:
        """The same from log p(s_k | F_i) (a list per hypothesis; 8 values: plain Python floats,
        which underflow to exactly 0 as numpy's do)."""
        exp = math.exp
        p = [exp(a) * b for a, b in zip(ll, self.posterior)]
        total = sum(p)
        if total > 0 and math.isfinite(total):
            self.posterior = [v / total for v in p]
        return self.posterior

    def step(self, m: MeasurementVector) -> BaselineStep:
        return self.step_with(m, self.diag.step(m))


_SHARED_FILTERS: "weakref.WeakSet[_HealthyModelFilter]" = weakref.WeakSet()


class _HealthyModelFilter:
    """The method's EKF, but with the health parameters frozen once learned: they adapt during the
    start and the first learn_s of steady running (the unit's own trim), then stay fixed, so a later
    fault stays in the innovations instead of being absorbed. `testing` says when the statistics run."""

    def __init__(self, config: dict):
        self.ekf = build_ekf(config)
        self.q_learn = self.ekf.q_density.copy()
        self.q_frozen = self.q_learn.copy()
        self.q_frozen[HEALTH] = 0.0
        self.learn_s = float(_bconf(config).get("learn_s", 10.0))
        self.u = [float(v) for v in config["ekf"]["u_default"]]      # the inputs, last valid held
        self.init = [False] * 5
        self._all_init = False
        self._steady_since: float | None = None
        self.testing = False
        self.config = config
        self.users: set[str] = set()
        self._last_m = None

    @classmethod
    def shared(cls, config: dict, user: str) -> "_HealthyModelFilter":
        """The filter of `config` not yet used by a baseline named `user` and not yet stepped:
        CusumBaseline and NisChi2Baseline built side by side (as the evaluation builds them) run
        the same filter on the same vectors, so they share one instead of running it twice."""
        for f in list(_SHARED_FILTERS):
            if f.config is config and f.ekf.t is None and user not in f.users:
                f.users.add(user)
                return f
        f = cls(config)
        f.users.add(user)
        _SHARED_FILTERS.add(f)
        return f

    def step(self, m: MeasurementVector):
        if m is self._last_m:                 # the other baseline sharing this filter already stepped it
            return self.ekf
        self._last_m = m
        # 5 channels and 8 inputs: plain Python on lists (numpy's per-call cost dominates here)
        u = self.u = m.held_inputs(self.u)
        y, valid_in, _, _ = m.lists()
        if m.y_all_usable():                  # the usual vector: every channel valid and finite
            valid = valid_in
        else:
            valid = [ok and v - v == 0.0 for ok, v in zip(valid_in, y)]     # valid and finite
        if not self._all_init:
            init, x = self.init, self.ekf.x
            for i in range(5):
                if valid[i] and not init[i]:      # a channel's first valid sample starts its state
                    x[i] = y[i]
                    init[i] = True
            self._all_init = all(init)
        if u[0] in STEADY_MODES:
            if self._steady_since is None:
                self._steady_since = m.t
        else:
            self._steady_since = None
        self.testing = self._steady_since is not None and m.t - self._steady_since >= self.learn_s
        self.ekf.step(m.t, y, valid, u, self.q_frozen if self.testing else self.q_learn)
        return self.ekf


class CusumBaseline:
    name = "cusum"

    def __init__(self, config: dict):
        bc = _bconf(config)
        self.k = float(bc.get("cusum_k", 0.5))
        self.h = float(bc.get("cusum_h", 8.0))
        self.f = _HealthyModelFilter.shared(config, self.name)
        self.gp = [0.0] * 5
        self.gm = [0.0] * 5

    def step(self, m: MeasurementVector) -> BaselineStep:
        ekf = self.f.step(m)
        if not self.f.testing:
            self.gp = [0.0] * 5
            self.gm = [0.0] * 5
            return BaselineStep(m.t, 0.0, "healthy")
        # per channel, in plain Python with numpy's semantics (nan_to_num, clip, maximum returning
        # its second argument on a tie, argmax the first maximum), so the numbers are the same
        k = self.k
        gp, gm = self.gp, self.gm
        best, i = -math.inf, 0
        for j, z in enumerate(ekf.step_lists[2]):          # the normalised innovations
            if z != z:
                z = 0.0                                   # a channel left out of the update
            z = -10.0 if z < -10.0 else (10.0 if z > 10.0 else z)
            a = gp[j] + z - k
            gp[j] = a = 0.0 if a < 0.0 else a
            b = gm[j] - z - k
            gm[j] = b = 0.0 if b < 0.0 else b
            g = a if a > b else b
            if g > best:
                best, i = g, j
        score = float(best)
        decision = _CHANNEL_FAULT[MEASURED_NAMES[i]] if score > self.h else "healthy"
        return BaselineStep(m.t, score, decision)


class NisChi2Baseline:
    name = "nis_chi2"

    def __init__(self, config: dict):
        bc = _bconf(config)
        self.window = int(bc.get("nis_window", 50))
        self.z_alpha = float(bc.get("nis_z_alpha", 3.09))   # one-sided 0.999
        self.f = _HealthyModelFilter.shared(config, self.name)
        self.nis_buf: deque = deque(maxlen=self.window)
        self.dof_buf: deque = deque(maxlen=self.window)
        self._dof_sum = 0                 # sum(dof_buf), kept as it goes (integers: exact)

    def step(self, m: MeasurementVector) -> BaselineStep:
        ekf = self.f.step(m)
        if not self.f.testing:
            self.nis_buf.clear()
            self.dof_buf.clear()
            self._dof_sum = 0
            return BaselineStep(m.t, 0.0, "healthy")
        self.nis_buf.append(ekf.nis)
        dof = self.dof_buf
        if len(dof) == self.window:
            self._dof_sum -= dof[0]      # the one the append drops
        dof.append(ekf.dof)
        self._dof_sum += ekf.dof
        s = sum(self.nis_buf)      # summed afresh, oldest first (a running sum would drift in the last bits)
        k = self._dof_sum
        if k == 0:
            return BaselineStep(m.t, 0.0, "healthy")
        # Wilson-Hilferty: (X/k)^(1/3) ~ N(1 - 2/(9k), 2/(9k))
        z = ((s / k) ** (1.0 / 3.0) - (1.0 - 2.0 / (9.0 * k))) / math.sqrt(2.0 / (9.0 * k))
        return BaselineStep(m.t, float(z), "unknown" if z > self.z_alpha else "healthy")


BASELINES = {c.name: c for c in (ThresholdBaseline, LiteralBayesBaseline, CusumBaseline, NisChi2Baseline)}
