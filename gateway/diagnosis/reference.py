"""References a fault cannot hide in: the type's healthy health parameters, narrowed by the unit's history.

The within-run signature (signature.py) measures the health estimates theta against a reference learned
in the run under test, so a fault that is there at power-on, or that begins before that reference settles
(in the start), is learned as normal. This module measures the same theta (the six health parameters and
the delivered fuel flow, SIGNATURE_NAMES order) against a reference from outside the run::

    theta_type(regime)    the type's healthy theta, calibrated on healthy logs of the type (never of the
                          unit under test; `apugw calibrate` writes it as the table [reference]):
        start   the mean over healthy starts at the start coordinate c, interpolated between bins of
                width start_bin (a bin no healthy start reached has no reference); c is start_axis:
                  "speed"  the highest rotor speed of this start so far, N / n_ref (what a start's EGT,
                           fuel and vibration follow: the light-off, the starter's assist, a critical
                           speed; starts that run slower or faster line up)
                  "time"   the time since the start began, s
                plus, per bin, a slope on the ambient a = [(T_in - 288.15)/10, (p_amb - 101.325)/10]
                (start_ambient: m_k + a^T A_k; a start's EGT and fuel follow the inlet air from the
                first crank on, so a cold or a hot day's start is not a fault)
        steady  phi^T C,  phi = [1, L/100, B/100, (T_oil - 60)/10, (T_in - 288.15)/10, (p_amb - 101.325)/10]
                (generator load L kW, bleed B %, oil temperature degC), outside operating-point holds
    delta_unit            the unit's own offset, from its healthy cycles (UnitHistory; 0 for a new unit),
                          shrunk towards the type; in the start per bin of the start coordinate
                          (UnitHistory.start_offset; learned and applied only once the filter has
                          converged, warmup_s after the start began), in steady running:
        delta = n s_u^2 / (n s_u^2 + s_c^2) mean_i d_i,   var = s_u^2 s_c^2 / (n s_u^2 + s_c^2)
                (d_i the mean steady deviation of healthy cycle i, s_u the type's unit-to-unit spread,
                s_c the scatter of one cycle's mean)
    dev_k = dev_(k-1) + (theta_k - theta_type - delta_unit - dev_(k-1)) (1 - exp(-dt / ema_s))
    sigma^2 = s_u^2 (1 + h) + s_w^2          a new unit (h: the ambient's leverage, TypeReference.leverage)
    sigma^2 = var + s_c^2 + s_w^2           a known unit (this cycle's own mean scatters by s_c about the unit's;
                                            s_c from the unit's own cycles where it has several, UnitHistory)
    (s_w the within-cycle scatter of dev; in the start: the spread of dev between healthy starts)

All in signature units (divided by [signature] scale). accel_deficit is not in this test: its reference
is already absolute (0, the healthy start curve) in the within-run signature.

The evidence of a unit's offset is one draw per cycle, not one per step, so it is not accumulated over
time as the within-run signature's is. The absolute log-likelihood of the current deviation,

    l_i = log p(dev_k | F_i),   F_i's mixture: the classifier's fault directions u_c with magnitude
          m_c ~ N(mu_c, s_c^2) along them, plus the healthy covariance D = diag(sigma^2):
          p(dev | c) = N(dev; mu_c u_c, D + s_c^2 u_c u_c^T)

is combined with the within-run posterior statically (gateway.diagnosis.diagnoser)::

    pi_k(F_i) ∝ max(pi_rel_k(F_i), p_0) exp(w l_i)

(p_0 = prior_fault: the probability that a unit arrives with F_i, which the within-run posterior, sinking to
its HMM's per-step onset floor, does not carry). The fault magnitudes' spread here is at least the magnitude
itself: a fault found at power-on may have grown to any size. Where no reference applies (an operating-point hold or the settling after the start, shutdown, a start
bin that no healthy start reached, a start later than healthy starts at its speed) the last l is held: a fault does not vanish when it cannot be measured.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gateway.diagnosis.signature import I_ACCEL, SIGNATURE_NAMES, START_MODES, STEADY_MODES
from gateway.estimation.model import P_STD, T_STD

N_SIG = len(SIGNATURE_NAMES)


OIL_TEMP_REF_C = 60.0
START_AXES = ("time", "speed")


class StartCoordinate:
    """Where a start is, for its reference: c_k = tau_k (time since the start began) or
    c_k = max(c_(k-1), N_k / n_ref) (the highest speed of this start so far); -1 outside a start."""

    def __init__(self, axis: str, n_ref: float):
        self.axis, self.n_ref = axis, float(n_ref)
        self.value = -1.0

    def step(self, starting: bool, tau: float, speed_rpm: float) -> float:
        if not starting:
            self.value = -1.0
        elif self.axis == "time":
            self.value = tau
        else:
            self.value = max(self.value, speed_rpm / self.n_ref, 0.0)
        return self.value


def operating_point(load_kw: float, bleed_pct: float, oil_temp_c: float, inlet_k: float, p_amb_kpa: float
                    ) -> list[float]:
    """phi = [1, L/100, B/100, (T_oil - 60)/10, (T_in - 288.15)/10, (p_amb - 101.325)/10]: the steady
    reference's regressors (the oil temperature sets the oil's viscosity, hence its pressure; it varies
    within a cycle, so its slope is learned apart from the unit)."""
    return [1.0, load_kw / 100.0, bleed_pct / 100.0, (oil_temp_c - OIL_TEMP_REF_C) / 10.0,
            (inlet_k - T_STD) / 10.0, (p_amb_kpa - P_STD) / 10.0]


N_PHI = 6
WITHIN = slice(1, 4)     # the regressors that vary within a cycle (load, bleed, oil temperature)
AMBIENT = slice(4, 6)    # those that do not (one point per cycle, confounded with the unit there)


@dataclass(frozen=True)
class TypeReference:
    """The type's healthy theta by regime, in signature units (the table [reference])."""

    steady_coef: np.ndarray       # (N_PHI, N_SIG): theta_type = phi @ steady_coef
    sigma_unit: np.ndarray        # (N_SIG,) unit-to-unit spread of a cycle's mean steady deviation
    sigma_within: np.ndarray      # (N_SIG,) scatter of the smoothed deviation within a cycle
    sigma_cycle: np.ndarray       # (N_SIG,) scatter of one cycle's mean deviation (a unit's cycle to cycle)
    start_bin: float              # the bins' width on the start coordinate (s or a fraction of n_ref)
    start_mean: np.ndarray        # (n_bins, N_SIG) mean theta at bin centres (c = (k + 1/2) start_bin)
    start_sigma: np.ndarray       # (n_bins, N_SIG) spread of theta between healthy starts there
    ema_s: float
    calibrated: bool              # False: no [reference] fitted, the test is off
    ambient_leverage: np.ndarray  # (3, 3) (X^T X)^-1 of the calibration logs' [1, dT, dp] design
    start_axis: str = "time"      # the start coordinate: "time" (s since the start began) or "speed"
    start_tau_mean: np.ndarray = field(default_factory=lambda: np.zeros(0))   # (n_bins,) when healthy starts reach a bin
    start_tau_sigma: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (n_bins,) its spread, s
    start_late_z: float = 4.0
    # (n_bins, 2, N_SIG) the start's theta per unit of [dT_in / 10, dp_amb / 10] per bin (zeros: none): a
    # start's EGT and fuel follow the inlet temperature and the air density from the first crank on
    start_ambient: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, N_SIG)))

    def __post_init__(self) -> None:
        if len(self.start_ambient) == 0:          # no ambient terms: zeros for every bin
            object.__setattr__(self, "start_ambient", np.zeros((len(self.start_mean), 2, N_SIG)))

    @classmethod
    def from_config(cls, rc: dict) -> "TypeReference":
        coef = np.asarray(rc["steady_coef"], float).reshape(N_PHI, N_SIG)
        start_mean = np.asarray(rc["start_mean"], float).reshape(-1, N_SIG)
        start_sigma = np.asarray(rc["start_sigma"], float).reshape(-1, N_SIG)
        if start_mean.shape != start_sigma.shape:
            from gateway.errors import UsageError
            raise UsageError(f"[reference] start_mean has {len(start_mean)} bins, start_sigma {len(start_sigma)}")
        axis = str(rc.get("start_axis", "time"))
        if axis not in START_AXES:
            from gateway.errors import UsageError
            raise UsageError(f"reference.start_axis = {axis!r}: use one of {', '.join(START_AXES)}")
        width = float(rc["start_bin_speed"] if axis == "speed" else rc["start_bin_s"])
        start_ambient = np.asarray(rc.get("start_ambient", []), float).reshape(-1, 2, N_SIG)
        if len(start_ambient) and len(start_ambient) != len(start_mean):
            from gateway.errors import UsageError
            raise UsageError(f"[reference] start_ambient has {len(start_ambient)} bins, start_mean {len(start_mean)}")
        return cls(coef, np.asarray(rc["sigma_unit"], float), np.asarray(rc["sigma_within"], float),
                   np.asarray(rc["sigma_cycle"], float), width, start_mean, start_sigma,
                   float(rc["ema_s"]), bool(rc["calibrated"]), np.asarray(rc["ambient_leverage"], float).reshape(3, 3),
                   axis, np.asarray(rc.get("start_tau_mean", []), float),
                   np.asarray(rc.get("start_tau_sigma", []), float), float(rc.get("start_late_z", 4.0)),
                   start_ambient)

    def leverage(self, phi: list[float]) -> float:
        """x^T (X^T X)^-1 x, x = [1, dT/10, dp/10]: how far this ambient is from the calibration logs'."""
        x = np.array([1.0, phi[4], phi[5]])
        return float(x @ self.ambient_leverage @ x)

    def steady(self, phi: list[float]) -> np.ndarray:
        """theta_type at an operating point (signature units)."""
        return np.asarray(phi) @ self.steady_coef

    def late(self, c: float, tau: float) -> bool:
        """Whether a start at coordinate c after tau s is later than healthy starts (speed axis only):
        tau > tau_mean(bin) + start_late_z tau_sigma(bin)."""
        k = int(c / self.start_bin) if c >= 0.0 else -1
        if not 0 <= k < len(self.start_tau_mean):
            return False
        return tau > self.start_tau_mean[k] + self.start_late_z * self.start_tau_sigma[k]

    def start_means(self, amb: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
        """(n_bins, N_SIG) a healthy start's mean theta per bin at the ambient amb = (dT_in / 10, dp_amb / 10):
        m_k + amb^T A_k."""
        return self.start_mean + np.einsum("j,kjs->ks", np.asarray(amb, float), self.start_ambient)

    def start(self, c: float, amb: tuple[float, float] = (0.0, 0.0)) -> tuple[np.ndarray, np.ndarray] | None:
        """(mean, spread) of a healthy start's theta at the start coordinate c and the ambient amb
        (start_means), linear between bin centres; None past the last bin (no healthy start was still
        starting there)."""
        n = len(self.start_mean)
        pos = c / self.start_bin - 0.5
        if n == 0 or c < 0.0 or pos > n - 1:
            return None
        k = min(max(int(math.floor(pos)), 0), n - 1)
        a = np.asarray(amb, float)
        if pos <= 0.0 or k == n - 1:
            return self.start_mean[k] + a @ self.start_ambient[k], self.start_sigma[k]
        f = pos - k
        mean = (1 - f) * (self.start_mean[k] + a @ self.start_ambient[k]) + \
            f * (self.start_mean[k + 1] + a @ self.start_ambient[k + 1])
        return mean, (1 - f) * self.start_sigma[k] + f * self.start_sigma[k + 1]


@dataclass(frozen=True)
class CycleReference:
    """What one healthy cycle tells of its unit: the means of theta and phi over its settled steady
    samples (d_i = theta_mean - phi_mean^T C for any calibration C: the steady reference is linear), and
    the mean theta of its start in each bin of width start_bin of the start coordinate (NaN: no sample)."""

    theta_mean: tuple[float, ...]
    phi_mean: tuple[float, ...]
    samples: int
    start_bin: float = 0.0
    start_theta: tuple = ()          # (n_bins,) tuples of N_SIG

    def deviation(self, ref: TypeReference) -> np.ndarray:
        return np.asarray(self.theta_mean) - ref.steady(list(self.phi_mean))

    def start_deviation(self, ref: TypeReference) -> np.ndarray | None:
        """(n_bins, N_SIG) this start's mean theta less the type's, per bin (NaN where it had none);
        None when its bins are not the reference's."""
        n = len(ref.start_mean)
        if n == 0 or self.start_bin != ref.start_bin or len(self.start_theta) != n:
            return None
        return np.asarray(self.start_theta, float) - ref.start_means(tuple(self.phi_mean[AMBIENT]))

    def as_dict(self) -> dict:
        d = {"theta_mean": list(self.theta_mean), "phi_mean": list(self.phi_mean), "samples": self.samples}
        if self.start_theta:
            d["start_bin"] = self.start_bin
            d["start_theta"] = [[None if math.isnan(v) else v for v in row] for row in self.start_theta]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "CycleReference":
        start = tuple(tuple(float("nan") if v is None else float(v) for v in row) for row in d.get("start_theta", ()))
        return cls(tuple(float(v) for v in d["theta_mean"]), tuple(float(v) for v in d["phi_mean"]),
                   int(d["samples"]), float(d.get("start_bin", 0.0)), start)


@dataclass
class UnitHistory:
    """A unit's healthy cycles (CycleReference each), oldest first."""

    unit: str = ""
    cycles: list[CycleReference] = field(default_factory=list)

    def offset(self, ref: TypeReference, prior_dof: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(delta_unit, var_unit, s_c^2) as in the module docstring; (0, s_u^2, s_c^2) with no history.

        The cycle scatter s_c^2 of this unit: its own cycles' scatter where it has several, with the type's
        s_c^2 as a prior of prior_dof degrees of freedom (a unit whose offset moves with the ambient more
        than the type's calibration could see shows it in its own history):
            s_c^2 = (nu0 s_c0^2 + sum_i (d_i - mean d)^2) / (nu0 + n - 1), bounded below by s_c0^2 / 4."""
        su2 = ref.sigma_unit ** 2
        sc2 = ref.sigma_cycle ** 2
        n = len(self.cycles)
        if n == 0:
            return np.zeros(N_SIG), su2, sc2
        d = np.array([c.deviation(ref) for c in self.cycles])
        mean = d.mean(axis=0)
        ss = ((d - mean) ** 2).sum(axis=0)
        sc2 = np.maximum((prior_dof * sc2 + ss) / (prior_dof + n - 1), sc2 / 4.0)
        gain = n * su2 / (n * su2 + sc2)
        return gain * mean, su2 * sc2 / (n * su2 + sc2), sc2

    def start_offset(self, ref: TypeReference) -> np.ndarray:
        """(n_bins, N_SIG) the unit's own start deviation per bin, shrunk towards the type's (0) as the
        steady offset is: gain = n / (n + r^2), n its starts with a sample in the bin, r = sigma_cycle /
        sigma_unit of the steady reference (how much one cycle scatters against how much units differ)."""
        n_bins = len(ref.start_mean)
        devs = [d for d in (c.start_deviation(ref) for c in self.cycles) if d is not None]
        if not devs or n_bins == 0:
            return np.zeros((n_bins, N_SIG))
        d = np.array(devs)                                           # (cycles, n_bins, N_SIG)
        have = np.isfinite(d)
        n = have.sum(axis=0)
        mean = np.where(n > 0, np.nansum(np.where(have, d, 0.0), axis=0) / np.maximum(n, 1), 0.0)
        r2 = (ref.sigma_cycle / np.maximum(ref.sigma_unit, 1e-12)) ** 2
        return n / (n + r2) * mean


def fault_directions(cc: dict, d: int = N_SIG) -> list[tuple[str, np.ndarray, float, float, float]]:
    """(hypothesis, unit direction u, magnitude mu, spread s, weight) of every fault mixture component,
    from [classifier]: the one catalogue of signature directions (the within-run classifier's too)."""
    idx = {s: i for i, s in enumerate(SIGNATURE_NAMES)}

    def unit(**kw):
        v = np.zeros(d)
        for k, val in kw.items():
            v[idx[k]] = val
        return v / np.linalg.norm(v)

    from gateway.contract import FAULTS
    mags = dict(zip(FAULTS, (float(v) for v in cc["fault_magnitude"])))
    spreads = dict(zip(FAULTS, (float(v) for v in cc["fault_spread"])))
    ce = float(cc.get("overtemp_fuel_coupling", 0.0))
    c = float(cc["fuel_egt_coupling"])
    cs = float(cc["fuel_sensor_egt_coupling"])
    cf = float(cc.get("fuel_sensor_fuel_coupling", 0.0))
    sensor = []
    for sign in (1.0, -1.0):
        sensor += [unit(speed_offset=sign), unit(egt_offset=sign), unit(oil_offset=sign),
                   unit(fuel_metering=sign, egt_offset=sign * cs, fuel_excess=sign * cf), unit(vib_excess=sign)]
    dirs = {
        "egt_overtemp": [unit(egt_offset=1.0, fuel_excess=ce)],
        "hung_start": [unit(accel_deficit=1.0)],
        "oil_pressure_drop": [unit(oil_offset=-1.0)],
        "fuel_flow_anomaly": [unit(fuel_metering=1.0, egt_offset=c), unit(fuel_metering=-1.0, egt_offset=-c)],
        "high_vibration": [unit(vib_excess=1.0)],
        "sensor_fault": sensor,
    }
    return [(h, u, mags[h], spreads[h], 1.0 / len(us)) for h, us in dirs.items() for u in us]


class AbsoluteLikelihood:
    """l_i = log p(dev | F_i) with a per-step diagonal healthy covariance (module docstring).

    With D^-1 = diag(lam) (lam = 0 leaves a component out) and r = dev - mu u, Sherman-Morrison gives
        (D + s^2 u u^T)^-1 = D^-1 - s^2 D^-1 u u^T D^-1 / (1 + s^2 u^T D^-1 u)
        log|D + s^2 u u^T| = log|D| + log(1 + s^2 u^T D^-1 u)
    and log|D| is the same for every hypothesis, so it is left out (the posterior is normalised).
    """

    def __init__(self, hypotheses: tuple[str, ...], cc: dict):
        comps = fault_directions(cc)
        self.n_hyp = len(hypotheses)
        h_index = {h: i for i, h in enumerate(hypotheses)}
        self.owner = np.array([h_index[h] for h, *_ in comps])
        self.U = np.array([u for _, u, *_ in comps])                 # (C, d)
        self.mu = np.array([m for _, _, m, _, _ in comps])
        # a unit that arrives with a fault has no typical magnitude: at least the magnitude's own size as spread
        self.s2 = np.array([max(s, m) ** 2 for _, _, m, s, _ in comps])
        self.logw = np.log(np.array([w for *_, w in comps]))
        self.inflation = float(cc["unknown_inflation"])
        self.i_unknown = h_index["unknown"]
        self.i_hung = h_index.get("hung_start")

    def loglik(self, dev: np.ndarray, lam: np.ndarray, starting: bool = False) -> np.ndarray:
        """(n_hyp,) log-likelihoods up to a common constant; healthy is hypothesis 0. starting: dev is
        measured against the start reference, where hung_start's likelihood is the mixture of healthy's
        and unknown's (its own direction, the acceleration deficit, is not in this test)."""
        R = dev[None, :] - self.mu[:, None] * self.U                # (C, d): r_c
        A = R * lam                                                  # D^-1 r_c
        g = (self.U * self.U) @ lam                                  # u_c^T D^-1 u_c
        ua = np.einsum("cd,cd->c", self.U, A)                        # u_c^T D^-1 r_c
        q = np.einsum("cd,cd->c", R, A) - self.s2 * ua * ua / (1.0 + self.s2 * g)
        comp = self.logw - 0.5 * q - 0.5 * np.log1p(self.s2 * g)
        out = np.full(self.n_hyp, -np.inf)
        for h in np.unique(self.owner):
            c = comp[self.owner == h]
            m = c.max()
            out[h] = m + math.log(np.exp(c - m).sum())
        q0 = float(dev @ (lam * dev))
        out[0] = -0.5 * q0
        k = int(np.count_nonzero(lam))
        out[self.i_unknown] = -0.5 * q0 / self.inflation - 0.5 * k * math.log(self.inflation)
        if starting and self.i_hung is not None:
            # a hung start bends the whole start curve in no direction known beforehand: as likely as
            # healthy or as the broad alternative, whichever the deviation favours (half each)
            out[self.i_hung] = float(np.logaddexp(out[0], out[self.i_unknown])) - math.log(2.0)
        return out


class AbsoluteTest:
    """Per step: the deviation from the type's (and unit's) reference and its log-likelihoods."""

    def __init__(self, ref: TypeReference, likelihood: AbsoluteLikelihood, history: UnitHistory | None = None,
                 weight: float = 1.0, converged_after_s: float = 5.0):
        """converged_after_s: the time from the first measurement the filter's health estimates take to
        converge ([signature] warmup_s); the start is tested, and the unit's start offset learned, only after
        it (measured from the start's beginning)."""
        self.converged_after_s = float(converged_after_s)
        self.ref = ref
        self.lik = likelihood
        self.weight = float(weight)
        self.history = history or UnitHistory()
        self.delta_unit, self.var_unit, self.cycle_var = self.history.offset(ref)
        self._lev_phi: tuple | None = None
        self._steady_sigma2 = ref.sigma_within ** 2
        self.mask = np.ones(N_SIG)
        self.mask[I_ACCEL] = 0.0
        self.dev: np.ndarray | None = None
        self.regime = "none"
        self.loglik = np.zeros(likelihood.n_hyp)
        self._sum_theta = np.zeros(N_SIG)            # sums over settled steady samples (the cycle's record)
        self._sum_phi = np.zeros(N_PHI)
        self._n_steady = 0
        n_bins = len(ref.start_mean)
        self.start_offset = self.history.start_offset(ref)  # (n_bins, N_SIG) the unit's own start
        self._start_sum = np.zeros((n_bins, N_SIG))        # the start's sums per bin (the cycle's record)
        self._start_n = np.zeros(n_bins)

    def step(self, t_dt: float, theta: np.ndarray, mode: float, start_c: float, u: list, oil_temp_c: float,
             steady_ok: bool) -> np.ndarray:
        """The held or new log-likelihoods (n_hyp,), already weighted (w l). theta in signature units."""
        regime, expected, sigma2 = "none", None, None
        if mode in STEADY_MODES and steady_ok:
            phi = operating_point(u[3], u[4], oil_temp_c, u[6], u[7])
            self._sum_theta += theta                    # the cycle's record (a history needs no calibration)
            self._sum_phi += phi
            self._n_steady += 1
            if not self.ref.calibrated:
                return self.loglik
            regime = "steady"
            raw = theta - self.ref.steady(phi)
            expected, sigma2 = self.delta_unit, self._steady_sigma(phi)
        elif mode in START_MODES and start_c >= 0.0 and self.ref.calibrated and not self.ref.late(start_c, u[8]):
            amb = ((u[6] - T_STD) / 10.0, (u[7] - P_STD) / 10.0)
            got = self.ref.start(start_c, amb)           # (u[8]: the time since the start began)
            if got is not None:
                regime = "start"
                mean, spread = got
                raw = theta - mean
                expected, sigma2 = np.zeros(N_SIG), spread ** 2      # the spread between starts, smoothed
                if u[8] >= self.converged_after_s:               # the unit's own start, where it shows
                    k = min(int(start_c / self.ref.start_bin), len(self.start_offset) - 1)
                    self._start_sum[k] += theta
                    self._start_n[k] += 1
                    expected = self.start_offset[k]
        if regime == "none":
            return self.loglik                          # held: no reference applies here
        x = raw - expected
        if regime != self.regime or self.dev is None:
            self.dev = x                                # a new regime: its own smoothing from here
        else:
            g = 1.0 - math.exp(-t_dt / self.ref.ema_s) if t_dt > 0.0 else 0.0
            self.dev = self.dev + (x - self.dev) * g
        self.regime = regime
        if regime == "start" and u[8] < self.converged_after_s:
            # smoothed from the start's first sample, as the calibration's starts were, but no evidence
            # yet: the filter's first estimates are its initial state and one sample's noise
            return self.loglik
        lam = self.mask / np.maximum(sigma2, 1e-12)
        ll = self.lik.loglik(self.dev, lam, regime == "start")
        self.loglik = self.weight * (ll - ll.max())
        return self.loglik

    def _steady_sigma(self, phi: list[float]) -> np.ndarray:
        """The healthy variance of dev (module docstring): a new unit's spread grows away from the
        calibration's ambient; a known unit's is its offset's uncertainty and one cycle's scatter."""
        amb = (phi[4], phi[5])
        if amb != self._lev_phi:
            self._lev_phi = amb
            if self.history.cycles:
                var = self.var_unit + self.cycle_var
            else:
                var = self.var_unit * (1.0 + self.ref.leverage(phi))
            self._steady_sigma2 = var + self.ref.sigma_within ** 2
        return self._steady_sigma2

    def cycle_record(self, min_samples: int = 500) -> CycleReference | None:
        """This cycle's record for the unit's history, or None with too little steady running (10 s)."""
        n = self._n_steady
        if n < min_samples:
            return None
        with np.errstate(invalid="ignore", divide="ignore"):
            start = self._start_sum / self._start_n[:, None]      # NaN in a bin without a sample
        return CycleReference(tuple((self._sum_theta / n).tolist()), tuple((self._sum_phi / n).tolist()), n,
                              self.ref.start_bin if len(start) else 0.0, tuple(tuple(r) for r in start.tolist()))


def fuse(posterior_rel: list[float], abs_loglik: np.ndarray, prior_fault: float) -> list[float]:
    """pi ∝ max(pi_rel, prior) exp(w l): the within-run posterior, each fault at least as probable as a unit
    arriving with it (prior_fault; the within-run posterior alone sinks to the HMM's per-step onset floor),
    times the absolute likelihood, normalised."""
    p = [a * math.exp(b) for a, b in zip(posterior_rel[:1] + [max(v, prior_fault) for v in posterior_rel[1:]],
                                            abs_loglik.tolist())]
    tot = sum(p)
    return [v / tot for v in p] if tot > 0.0 else list(posterior_rel)


__all__ = ["StartCoordinate", "START_AXES", "TypeReference", "CycleReference", "UnitHistory", "AbsoluteLikelihood", "AbsoluteTest", "fault_directions",
           "operating_point", "fuse", "N_PHI"]
