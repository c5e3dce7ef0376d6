"""Diagnoser: MeasurementVector in, DiagnosisStep out (EKF -> signature -> classifier -> alarms).

    d = Diagnoser(load_config())
    step = d.step(m)          # one per assembled measurement vector
    d.set_comm_ok(False, t)   # the pipeline saw the ECU go silent -> COMM_FAULT

No I/O; every number comes from the configuration (gateway/data/diagnosis.toml).
"""

from __future__ import annotations

import numpy as np

from gateway.contract import FAULTS, HYPOTHESES
from gateway.diagnosis.alarms import AlarmLatch, FaultEvent
from gateway.diagnosis.classifier import (GaussianMixtureLikelihood, RecursiveClassifier, decide_risk,
                                          decide_threshold, transition_matrix)
from gateway.diagnosis.reference import (AbsoluteLikelihood, AbsoluteTest, StartCoordinate, TypeReference,
                                         UnitHistory, OIL_TEMP_REF_C, fault_directions, fuse)
from gateway.diagnosis.signature import SIGNATURE_NAMES, START_MODES, STEADY_MODES, SignatureTracker
from gateway.estimation.ekf import Ekf, std_of
from gateway.estimation.model import HEALTH as HEALTH_SLICE
from gateway.estimation.model import IA, IN, IW, N_STATE, STATE_NAMES, ApuModel, ModelParams
from gateway.faults.catalogue import FaultCatalogue
from gateway.records import MadeOnAccess, MeasurementVector

H_INDEX = {h: i for i, h in enumerate(HYPOTHESES)}
S_INDEX = {s: i for i, s in enumerate(SIGNATURE_NAMES)}


class DiagnosisStep:
    """One step of the diagnosis: the estimate, the innovation, the posterior, the decision.

    t, state (x), state_names, std (sqrt of diag P), y_pred, innovation, normalized, nis, dof,
    gated, posterior (and posterior_list, its values as a list), map_hypothesis, map_probability,
    decision, alarms, health_state, events, signature, stuck, signature_loglik (log p(signature |
    F_i) per hypothesis, before any weighting).

    std, y_pred, innovation, normalized, gated and stuck are made on first access from the
    filter's covariance and lists: most steps are read only for their posterior and decision
    (the evaluation reads none of them), and ten small arrays a step cost more than the rest of
    this record. The arrays a step holds are its own: the filter makes new ones every step.
    """

    __slots__ = ("t", "state", "state_names", "_P", "_std", "_lists", "_y_pred", "_innovation", "_normalized",
                 "_gated", "_stuck", "nis", "dof", "posterior", "posterior_list", "map_hypothesis",
                 "map_probability", "decision", "alarms", "health_state", "events", "signature",
                 "signature_loglik")

    def __init__(self, t: float, state: np.ndarray, state_names: tuple, P: np.ndarray, lists: tuple,
                 nis: float, dof: int, posterior: np.ndarray, posterior_list: list, map_hypothesis: str,
                 map_probability: float, decision: str, alarms: tuple, health_state: str, events: list,
                 signature: np.ndarray | None, signature_loglik: list | None):
        """lists: (y_pred, innovation, normalized, gated, stuck) as the filter keeps them."""
        self.t, self.state, self.state_names, self._P, self._lists = t, state, state_names, P, lists
        self._std = self._y_pred = self._innovation = self._normalized = self._gated = self._stuck = None
        self.nis, self.dof, self.posterior, self.posterior_list = nis, dof, posterior, posterior_list
        self.map_hypothesis, self.map_probability, self.decision = map_hypothesis, map_probability, decision
        self.alarms, self.health_state, self.events = alarms, health_state, events
        self.signature, self.signature_loglik = signature, signature_loglik

    def lists(self) -> tuple:
        """(y_pred, innovation, normalized, gated, stuck) as the lists the filter and the data-quality
        check made (the arrays' values; do not modify: the arrays are made from them on access)."""
        return self._lists

    std = MadeOnAccess(lambda s: std_of(s._P))
    y_pred = MadeOnAccess(lambda s: np.array(s._lists[0]))
    innovation = MadeOnAccess(lambda s: np.array(s._lists[1]))
    normalized = MadeOnAccess(lambda s: np.array(s._lists[2]))
    gated = MadeOnAccess(lambda s: np.array(s._lists[3]))
    stuck = MadeOnAccess(lambda s: np.array(s._lists[4]))


def build_likelihood(cc: dict, d: int = len(SIGNATURE_NAMES)) -> GaussianMixtureLikelihood:
    """The mixture components of every hypothesis from [classifier] (see classifier.py): healthy N(0, S0),
    each fault's directions u with magnitude m ~ N(mu, s^2) along them, N(mu u, S0 + s^2 u u^T), and
    `unknown` N(0, S0 unknown_inflation)."""
    sig0 = np.asarray(cc["healthy_sigma"], float)
    S0 = np.diag(sig0 ** 2)
    means, covs, weights, owner = [np.zeros(d)], [S0], [1.0], [0]
    for hyp, u, m, s, w in fault_directions(cc, d):
        means.append(m * u)
        covs.append(S0 + s * s * np.outer(u, u))
        weights.append(w)
        owner.append(H_INDEX[hyp])
    means.append(np.zeros(d)); covs.append(S0 * float(cc["unknown_inflation"]))
    weights.append(1.0); owner.append(H_INDEX["unknown"])
    return GaussianMixtureLikelihood(np.array(means), np.array(covs), np.array(weights), np.array(owner),
                                     len(HYPOTHESES))


def cost_matrix(cc: dict, n: int = len(HYPOTHESES)) -> np.ndarray:
    """C[j, i]: cost of deciding j when i is true."""
    C = np.full((n, n), float(cc["cost_wrong_fault"]))
    C[0, :] = float(cc["cost_missed"])
    C[:, 0] = float(cc["cost_false_alarm"])
    np.fill_diagonal(C, 0.0)
    return C


def build_classifier(cfg: dict) -> RecursiveClassifier:
    cc = cfg["classifier"]
    n = len(HYPOTHESES)
    M = transition_matrix(n, float(cc["step_s"]), float(cc["onset_rate_per_s"]),
                          float(cc["clear_rate_per_s"]), float(cc["switch_rate_per_s"]))
    ph = float(cc["prior_healthy"])
    prior = np.full(n, (1.0 - ph) / (n - 1))
    prior[0] = ph
    return RecursiveClassifier(build_likelihood(cc), M, np.maximum(prior, 1e-12),
                               kappa=float(cc["likelihood_temper"]), cost=cost_matrix(cc))


def build_ekf(cfg: dict, model: ApuModel | None = None) -> Ekf:
    ec = cfg["ekf"]
    model = model or ApuModel(ModelParams.from_config(cfg["model"]))
    q = np.concatenate([ec["q_physical"], ec["q_health"]]).astype(float) ** 2
    p0 = np.concatenate([ec["p0_physical"], ec["p0_health"]]).astype(float)
    return Ekf(model, q, np.asarray(ec["r_sigma"], float), np.zeros(N_STATE), p0,
               gate_sigma=float(ec["gate_sigma"]), gate_max_consecutive=int(ec["gate_max_consecutive"]),
               dt_min=float(ec["dt_min"]), dt_max=float(ec["dt_max"]))


class Diagnoser:
    """The whole diagnosis chain for one APU."""

    def __init__(self, config: dict | None = None, history: UnitHistory | None = None):
        """history: the unit's healthy cycles (per serial number, from the trend store); None: a new unit."""
        if config is None:
            from gateway.config import load_config
            config = load_config()
        self.config = config
        ec, sc, cc, ac = config["ekf"], config["signature"], config["classifier"], config["alarms"]
        self.model = ApuModel(ModelParams.from_config(config["model"]))
        self.ekf = build_ekf(config, self.model)
        self.q_run = self.ekf.q_density.copy()
        self.q_run[IA] = 0.0                               # the start's deficit is held while running
        self.q_start = np.concatenate([ec["q_physical_transient"], ec["q_health_transient"]]).astype(float) ** 2
        self.classifier = build_classifier(config)
        self.signature = SignatureTracker(
            np.asarray(sc["scale"], float), float(sc["tau_ref_s"]), float(sc["tau_ref_transient_s"]),
            float(sc["transient_hold_s"]), float(sc["setpoint_step_rpm"]), float(sc["load_step_kw"]),
            float(sc["bleed_step_pct"]), float(sc["freeze_below_healthy"]), float(sc["warmup_s"]),
            float(sc["settle_s"]), bool(sc["carry_over"]), float(sc.get("op_predict_max", 0.0)),
            float(sc.get("op_learn_p_healthy", 0.9)), float(sc.get("fuel_command_resolution_pct", 0.0)),
            sc.get("tau_ref_hold_s"), float(sc.get("fuel_carry_lookback_s", 0.0)))
        self.hold_evidence_weight = float(cc.get("hold_evidence_weight", 1.0))
        # the reference from outside the run (the type's healthy theta, the unit's history)
        rc = config["reference"]
        type_ref = TypeReference.from_config(rc)
        self.reference = AbsoluteTest(type_ref, AbsoluteLikelihood(HYPOTHESES, cc), history,
                                      float(rc["evidence_weight"]), float(sc["warmup_s"]))
        self._start_c = StartCoordinate(type_ref.start_axis, self.model.p.n_ref)
        self._inv_scale = 1.0 / np.asarray(sc["scale"], float)
        self.prior_fault = float(rc["prior_fault"])
        self._oil_temp = OIL_TEMP_REF_C
        self._posterior: list = list(self.classifier.posterior_list)
        self.catalogue = FaultCatalogue.default()
        self.alarms = AlarmLatch(float(ac["raise_s"]), float(ac["clear_s"]), float(ac["clear_probability"]),
                                 float(ac["advisory_probability"]), self.catalogue)
        self.beta = float(cc["beta"])
        self.rule = str(cc["decision_rule"])
        if self.rule not in ("threshold", "map", "risk"):
            from gateway.errors import UsageError
            raise UsageError(f"classifier.decision_rule = {self.rule!r}: use threshold, map or risk")
        self.stuck_samples = int(sc["stuck_samples"])
        self.invalid_timeout_s = float(sc["invalid_timeout_s"])
        self.stuck_log_lr = float(cc["stuck_log_lr"])
        # INPUTS (the last valid value of each held) + the time since the start began
        self._ul = [float(v) for v in ec["u_default"]] + [-1.0]
        self._all_initialised = False
        self._start_t: float | None = None
        self._initialised = np.zeros(5, bool)
        self._last_y: list = [None] * 5
        self._repeat = [0] * 5
        self._last_valid_t: list = [None] * 5
        self._t_prev: float | None = None
        self._sensor_idx = H_INDEX["sensor_fault"]

    def set_comm_ok(self, ok: bool, t: float) -> None:
        self.alarms.set_comm_ok(ok, t)

    @property
    def held_inputs(self) -> list[float]:
        """The inputs the last step used (INPUT_NAMES order, each the last valid value), then the time
        since the start began (s, < 0 when not starting). Read only."""
        return self._ul

    @property
    def start_coordinate(self) -> float:
        """Where the last step was in its start, for the start reference (reference.StartCoordinate);
        -1 outside a start."""
        return self._start_c.value

    @property
    def oil_temp_c(self) -> float:
        """The oil temperature the reference's last step used (the last valid value) [degC]."""
        return self._oil_temp

    def _initialise_channels(self, y: np.ndarray, valid: np.ndarray) -> None:
        """Start each physical state at its first valid measurement (the filter then converges)."""
        new = valid & ~self._initialised
        if new.any():
            x = self.ekf.x.copy()               # a new array: the last step's record holds the old one
            for i in np.flatnonzero(new):
                x[i] = y[i]
            self.ekf.x = x
            self._initialised |= new

    def step(self, m: MeasurementVector) -> DiagnosisStep:
        # 5 channels and 8 inputs: plain Python on lists (numpy's per-call cost dominates here)
        t = float(m.t)
        yl, valid_in, _, _ = m.lists()
        ul = self._ul
        m.hold_inputs(ul)                               # the last valid value of each input
        mode = ul[0]
        if mode in START_MODES:                         # time since the start began (start curve)
            if self._start_t is None:
                self._start_t = t
            ul[8] = t - self._start_t
        else:
            self._start_t = None
            ul[8] = -1.0
        # data quality: exact repeats (stuck sensor) and long invalidity
        last, rep, lvt = self._last_y, self._repeat, self._last_valid_t
        stuck_l, long_invalid, use_l = [False] * 5, False, [False] * 5
        live = mode in STEADY_MODES          # a sensor at a floor (fuel 0 in shutdown) repeats legitimately
        stuck_samples = self.stuck_samples
        for i in range(5):
            v = yl[i]
            if valid_in[i] and v - v == 0.0:  # valid and finite
                rep[i] = rep[i] + 1 if (live and v == last[i]) else 0
                last[i] = v
                lvt[i] = t
                if rep[i] >= stuck_samples:
                    stuck_l[i] = True
                else:
                    use_l[i] = True
            else:
                rep[i] = 0
                if lvt[i] is not None and t - lvt[i] > self.invalid_timeout_s:
                    long_invalid = True
        any_stuck = True in stuck_l
        if not self._all_initialised:
            self._initialise_channels(np.array(yl), np.array(use_l))
            self._all_initialised = bool(self._initialised.all())
        dt = 0.0 if self._t_prev is None else t - self._t_prev
        self._t_prev = t
        q = self.q_run if live else self.q_start
        ekf = self.ekf
        ekf.step(t, yl, use_l, ul, q)
        x = ekf.x
        clf = self.classifier
        sig = self.signature.step(t, dt if dt > 0.0 else 0.0, x, ul, self._posterior[0])
        sig_ll = clf.lik.loglik_list(sig)                # log p(s_k | F_i): the signature's evidence
        ll = sig_ll
        if self.signature.in_hold and self.hold_evidence_weight < 1.0:
            # operating-point step: the health estimates still converge to the new point and the
            # mismatch there is not known yet, so the signature weighs less (stuck evidence is kept)
            w = self.hold_evidence_weight
            ll = [w * a for a in sig_ll]
        if any_stuck:
            ll = list(ll)
            ll[self._sensor_idx] += self.stuck_log_lr
        clf.step_loglik(ll)
        theta = np.append(x[HEALTH_SLICE], x[IW]) * self._inv_scale
        oil_t = m.aux.get("oil_temp")
        if oil_t is not None:
            self._oil_temp = oil_t                       # the last valid value, held
        start_c = self._start_c.step(mode in START_MODES and ul[8] >= 0.0, ul[8], float(x[IN]))
        abs_ll = self.reference.step(dt, theta, mode, start_c, ul, self._oil_temp, self.signature.settled(t))
        post_l = fuse(clf.posterior_list, abs_ll, self.prior_fault)       # within-run posterior x the absolute likelihood
        self._posterior = post_l
        post = np.array(post_l)
        if self.rule == "threshold":
            k = decide_threshold(post_l, self.beta)
        elif self.rule == "map":
            k = post_l.index(max(post_l))
        else:
            k = decide_risk(clf.cost, post_l)
        decision = HYPOTHESES[k]
        dq_ok = not (any_stuck or long_invalid)
        events: list[FaultEvent] = self.alarms.step(t, decision, post_l, dq_ok)
        pmap = max(post_l)
        kmap = post_l.index(pmap)
        return DiagnosisStep(
            t, x, STATE_NAMES, ekf.P, ekf.step_lists + (stuck_l,), ekf.nis, ekf.dof,
            post, post_l, HYPOTHESES[kmap], pmap, decision, self.alarms.alarms, self.alarms.health_state, events,
            sig, sig_ll)

__all__ = ["Diagnoser", "DiagnosisStep", "build_classifier", "build_ekf", "build_likelihood"]
