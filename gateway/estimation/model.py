"""The gateway's own model of the APU: x_{k+1} = f(x_k, u_k, dt), y_k = h(x_k), with analytic Jacobians.

This model is the gateway's, written from the physics in design.md and the sensor
datasheets, never from the simulator's plant. Its coefficients are identified from
healthy data by least squares (gateway.estimation.calibrate) and kept in
gateway/data/diagnosis.toml, table [model].

State x (STATE_NAMES order)::

    0 rotor_speed      N    rpm    true spool speed
    1 egt              T    K      true exhaust gas temperature
    2 oil_pressure     P    kPa    true oil pressure at the pump outlet
    3 fuel_flow        W    kg/h   true metered fuel flow
    4 vibration        V    mm/s   true case vibration (RMS)
    5 egt_offset       dT   K      EGT above its fuel-air schedule        (health, random walk)
    6 oil_offset       dP   kPa    oil pressure above its speed schedule  (health, random walk)
    7 fuel_metering    eta  -      fuel flow / what FuelCommand implies - 1 (health, random walk)
    8 vib_excess       dV   mm/s   vibration above its speed^2 schedule   (health, random walk)
    9 accel_deficit    a    -      fraction of the commanded speed the spool falls short of (health)
   10 speed_offset     bN   rpm    speed sensor reading minus true speed  (health, random walk)

Inputs u (gateway.contract.INPUT_NAMES order): mode, speed_setpoint (rpm), fuel_command (%),
generator_load (kW), bleed_demand (%), starter_on, inlet_temp (K), ambient_pressure (kPa);
optionally a 9th entry, the time since the start began (s, the Diagnoser supplies it; < 0 or
absent = not starting).

Each physical state is a first-order lag towards a steady-state schedule, discretised
exactly for any dt (so a long gap between frames cannot make it unstable)::

    e_j   = exp(-dt / tau_j)
    x_j'  = s_j(x, u) + (x_j - s_j(x, u)) e_j          (physical states)
    x_h'  = x_h                                        (health parameters: random walks)

with the schedules (Nr = max(N / n_ref, nr_min), pr = ambient_pressure / 101.325,
L = generator_load / load_ref, B = bleed_demand / 100)::

    s_N = N_start(tau) (1 - a)   while starting (mode START/ACCEL, tau = time since start within
                                 the healthy start curve N_start, a table at 1 s steps; before
                                 deficit_from_s, i.e. before light-off, without the (1 - a))
    s_N = N_sp                   otherwise: the speed governor holds the set point; a is held
    s_W = (1 + eta) (w0 + w1 FuelCommand)                     fuel metering
    s_T = e0 + et T_in + e1 q + eb B + el L + dT,  q = W theta_in / (Nr pr), theta_in = T_in / 288.15
                                 EGT rises with inlet temperature and fuel-air ratio (bleed and
                                 generator load add work the turbine must extract)
    s_P = p0 + p1 Nr + p2 Nr^2 + dP                           oil pump on spool speed
    s_V = v0 + v2 Nr^2 + dV                                   imbalance force ~ speed^2

In OFF and SHUTDOWN the spool runs down against drag, dN/dt = -(c N^2 + d N), solved exactly::

    N' = N e / (1 + (c/d) N (1 - e)),  e = exp(-d dt)

and the EGT schedule loses its fuelled offset: s_T = T_in + e1 q + dT (EGT falls to the inlet).

and the measurement (linear, so H is constant)::

    h(x) = [N + bN, T, P, W, V]

F = df/dx is computed analytically in `jacobian_f`; H = dh/dx in `jacobian_h`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

STATE_NAMES: tuple[str, ...] = (
    "rotor_speed", "egt", "oil_pressure", "fuel_flow", "vibration",
    "egt_offset", "oil_offset", "fuel_metering", "vib_excess", "accel_deficit", "speed_offset",
)
STATE_UNITS: tuple[str, ...] = ("rpm", "K", "kPa", "kg/h", "mm/s", "K", "kPa", "", "mm/s", "", "rpm")
N_STATE = len(STATE_NAMES)
N_MEAS = 5
PHYSICAL = slice(0, 5)
HEALTH = slice(5, N_STATE)
HEALTH_NAMES: tuple[str, ...] = STATE_NAMES[5:]

# indices into x
IN, IT, IP, IW, IV, IDT, IDP, IETA, IDV, IA, IBN = range(N_STATE)
# indices into u
U_MODE, U_SP, U_CMD, U_LOAD, U_BLEED, U_STARTER, U_TIN, U_PAMB, U_TSTART = range(9)
# the entries of F that f_and_jacobian writes, as (row, column); the measured rows are also H's rows
_JAC_ENTRIES = ((IN, IN), (IN, IA),
                (IT, IT), (IT, IW), (IT, IN), (IT, IDT),
                (IP, IP), (IP, IN), (IP, IDP),
                (IW, IW), (IW, IETA),
                (IV, IV), (IV, IN), (IV, IDV))
# h(x) = [N + bN, T, P, W, V]: row i of H F is F's row MEAS_ROW[i] (plus the constant e_bN in row 0)
MEAS_ROW = (IN, IT, IP, IW, IV)
START_MODES = (1.0, 2.0)         # START, ACCEL (gateway.contract.MODES)
UNFUELLED_MODES = (0.0, 6.0)     # OFF, SHUTDOWN: no fuel, the spool runs down
P_STD = 101.325  # kPa, ISA sea level
T_STD = 288.15   # K, ISA sea level
DT_CACHE_SIZE = 64  # entries of a per-dt cache before it is emptied (timestamps with jitter: every dt new)


def remember(cache: dict, key, value):
    """cache[key] = value, returned; a cache already holding DT_CACHE_SIZE entries is emptied first.

    The per-dt caches (the lags' decays here, the EKF's Q_J, the signature's hold gains): frame times
    differ by a handful of distinct floats, so a dt comes back nearly every step though rarely twice
    in a row; with jittered times every dt is new, and the bound keeps the cache small."""
    if len(cache) >= DT_CACHE_SIZE:
        cache.clear()
    cache[key] = value
    return value


@dataclass
class ModelParams:
    """Coefficients of the schedules and lags (see the module docstring). Units in diagnosis.toml."""

    n_ref: float = 50500.0
    nr_min: float = 0.05
    tau_n: float = 0.8
    tau_t: float = 1.5
    tau_p: float = 0.3
    tau_w: float = 0.2
    tau_v: float = 0.3
    w0: float = 0.0
    w1: float = 1.6
    e0: float = 20.0
    et: float = 1.0
    e1: float = 3.5
    eb: float = 0.0
    el: float = 0.0
    p0: float = 5.0
    p1: float = 20.0
    p2: float = 330.0
    v0: float = 0.3
    v2: float = 3.0
    start_curve: tuple = ()      # healthy N during the start at tau = 0, 1, 2, ... s [rpm]
    deficit_from_s: float = 8.0  # the acceleration deficit acts from this tau on (after light-off) [s]
    spool_c: float = 6.6e-6      # spool-down drag, quadratic term [1/(rpm s)]
    spool_d: float = 0.0066      # spool-down drag, linear term [1/s]

    @classmethod
    def from_config(cls, table: dict) -> "ModelParams":
        names = {f.name for f in fields(cls)}
        kw = {}
        for k, v in table.items():
            if k in names:
                kw[k] = tuple(float(a) for a in v) if isinstance(v, list) else float(v)
        return cls(**kw)

    def as_dict(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class ApuModel:
    """f, h and their Jacobians for one parameter set. Pure functions of (x, u, dt); no state."""

    def __init__(self, params: ModelParams | None = None):
        self.p = params or ModelParams()
        self.H = np.zeros((N_MEAS, N_STATE))
        self.H[0, IN] = 1.0
        self.H[0, IBN] = 1.0
        self.H[1, IT] = 1.0
        self.H[2, IP] = 1.0
        self.H[3, IW] = 1.0
        self.H[4, IV] = 1.0
        self._curve = np.asarray(self.p.start_curve, float)
        self._decays: dict = {}                # f_and_jacobian's exp(-dt / tau) per dt
        self._jac_array = None                 # the F array f_and_jacobian last wrote, a view of it and
        self._jac_view = None                  # the flat indices it writes there
        self._jac_flat = self._jac_flat_h = ()

    def __getstate__(self) -> dict:
        """Copies and pickles leave out f_and_jacobian's memoryview (it cannot be pickled; it is
        made again on the next call, for whatever F that call is given)."""
        state = self.__dict__.copy()
        state["_jac_array"] = state["_jac_view"] = None
        return state

    def speed_target(self, u: np.ndarray) -> tuple[float, bool]:
        """(N target, whether the start curve applies): the start curve while starting, else N_sp."""
        curve = self._curve
        if len(u) > U_TSTART and u[U_MODE] in START_MODES and curve.size:
            tau = u[U_TSTART]
            if 0.0 <= tau < curve.size - 1:
                i = int(tau)
                return curve[i] + (curve[i + 1] - curve[i]) * (tau - i), tau >= self.p.deficit_from_s
        return u[U_SP], False

    # -- pieces shared by f and F -------------------------------------------------------------
    def _nr(self, n: float) -> tuple[float, float]:
        """Nr = max(N/n_ref, nr_min) and dNr/dN."""
        p = self.p
        nr = n / p.n_ref
        if nr > p.nr_min:
            return nr, 1.0 / p.n_ref
        return p.nr_min, 0.0

    def schedules(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Steady-state targets s(x, u) of the five physical states (N, T, P, W, V)."""
        p = self.p
        nr, _ = self._nr(x[IN])
        pr = u[U_PAMB] / P_STD
        q = x[IW] * u[U_TIN] / (T_STD * nr * pr)
        target, starting = self.speed_target(u)
        if u[U_MODE] in UNFUELLED_MODES:
            t_base = u[U_TIN]
        else:
            t_base = p.e0 + p.et * u[U_TIN] + p.eb * u[U_BLEED] + p.el * u[U_LOAD]
        return np.array([
            target * (1.0 - x[IA]) if starting else target,
            t_base + p.e1 * q + x[IDT],
            p.p0 + p.p1 * nr + p.p2 * nr * nr + x[IDP],
            (1.0 + x[IETA]) * (p.w0 + p.w1 * u[U_CMD]),
            p.v0 + p.v2 * nr * nr + x[IDV],
        ])

    def decays(self, dt: float) -> np.ndarray:
        p = self.p
        return np.exp(-dt / np.array([p.tau_n, p.tau_t, p.tau_p, p.tau_w, p.tau_v]))

    # -- f and F ------------------------------------------------------------------------------
    def f(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """x_{k+1} = f(x_k, u_k, dt): exact lag discretisation, health parameters held."""
        out = x.copy()
        s = self.schedules(x, u)
        e = self.decays(dt)
        out[:5] = s + (x[:5] - s) * e
        if u[U_MODE] in UNFUELLED_MODES:
            out[IN] = self._spool_down(x[IN], dt)[0]
        return out

    def _spool_down(self, n: float, dt: float) -> tuple[float, float]:
        """(N', dN'/dN) of dN/dt = -(c N^2 + d N) over dt (exact)."""
        p = self.p
        e = math.exp(-p.spool_d * dt)
        k = p.spool_c / p.spool_d
        den = 1.0 + k * n * (1.0 - e)
        return n * e / den, e / (den * den)

    def jacobian_f(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """F = df/dx at (x, u, dt).

        With x_j' = s_j + (x_j - s_j) e_j:  dx_j'/dx_i = (1 - e_j) ds_j/dx_i + e_j [i == j].
        """
        F = np.eye(N_STATE)
        self.fill_jacobian_f(F, x, u, dt)
        return F

    def fill_jacobian_f(self, F: np.ndarray, x: np.ndarray, u: np.ndarray, dt: float) -> None:
        """Write F into a preallocated (n, n) array whose health block is already identity and
        whose other entries are only the ones written here (see ekf.py)."""
        p = self.p
        nr, dnr = self._nr(x[IN])
        pr = u[U_PAMB] / P_STD * T_STD / u[U_TIN]     # corrected: q = W / (Nr pr) with this pr
        en = math.exp(-dt / p.tau_n)
        et = math.exp(-dt / p.tau_t)
        ep = math.exp(-dt / p.tau_p)
        ew = math.exp(-dt / p.tau_w)
        ev = math.exp(-dt / p.tau_v)
        gn, gt, gp, gw, gv = 1.0 - en, 1.0 - et, 1.0 - ep, 1.0 - ew, 1.0 - ev
        # N row: s_N = N_start(tau) (1 - a) while starting, N_sp otherwise; spool-down unfuelled
        target, starting = self.speed_target(u)
        F[IN, IN] = en
        F[IN, IA] = -gn * target if starting else 0.0
        if u[U_MODE] in UNFUELLED_MODES:
            F[IN, IN] = self._spool_down(x[IN], dt)[1]
        # T row: s_T = e0 + et T_in + e1 W theta_in / (Nr pr) + eb B + el L + dT
        F[IT, IT] = et
        F[IT, IW] = gt * p.e1 / (nr * pr)
        F[IT, IN] = -gt * p.e1 * x[IW] * dnr / (nr * nr * pr)
        F[IT, IDT] = gt
        # P row: s_P = p0 + p1 Nr + p2 Nr^2 + dP
        F[IP, IP] = ep
        F[IP, IN] = gp * (p.p1 + 2.0 * p.p2 * nr) * dnr
        F[IP, IDP] = gp
        # W row: s_W = (1 + eta)(w0 + w1 cmd)
        F[IW, IW] = ew
        F[IW, IETA] = gw * (p.w0 + p.w1 * u[U_CMD])
        # V row: s_V = v0 + v2 Nr^2 + dV
        F[IV, IV] = ev
        F[IV, IN] = gv * 2.0 * p.v2 * nr * dnr
        F[IV, IDV] = gv

    def f_and_jacobian(self, F: np.ndarray, x, u, dt: float) -> list[float]:
        """x_{k+1} = f(x, u, dt) as a list, and F = df/dx written into F, in one pass of scalar
        arithmetic (the EKF's hot path: Python floats are several times cheaper than numpy scalars
        for 11 states; `f` and `jacobian_f` are the readable versions and the tests hold the three
        to each other).

        F is either (n, n), F itself, or (n + 5, n), G = [F; H F] (the EKF's stacked Jacobian): the
        rows below n are then written too, row i being F's row MEAS_ROW[i] (H F's extra 1 at
        [n, bN] never changes). Only the entries in _JAC_ENTRIES are written: the array's other
        entries must already hold F's constant part (the health block's identity, zeros)."""
        p = self.p
        if F is not self._jac_array:                 # item writes through a memoryview of F's buffer:
            self._prepare_jacobian_target(F)          # ~3x cheaper than F[i, j] = v
        f = self._jac_view
        (a_n_n, a_n_a, a_t_t, a_t_w, a_t_n, a_t_dt, a_p_p, a_p_n, a_p_dp,
         a_w_w, a_w_eta, a_v_v, a_v_n, a_v_dv) = self._jac_flat
        (b_n_n, b_n_a, b_t_t, b_t_w, b_t_n, b_t_dt, b_p_p, b_p_n, b_p_dp,
         b_w_w, b_w_eta, b_v_v, b_v_n, b_v_dv) = self._jac_flat_h
        xl = x if type(x) is list else x.tolist()
        ul = u if type(u) is list else u.tolist()
        n, t, pp, w, v, dT, dP, eta, dV, a = xl[:10]
        mode, cmd, t_in = ul[U_MODE], ul[U_CMD], ul[U_TIN]
        nr = n / p.n_ref
        if nr > p.nr_min:
            dnr = 1.0 / p.n_ref
        else:
            nr, dnr = p.nr_min, 0.0
        pr = ul[U_PAMB] / P_STD * T_STD / t_in        # q = W / (Nr pr) with this pr
        decay = self._decays.get(dt)                  # the lags' decays depend on dt alone: once per dt
        if decay is None:
            decay = remember(self._decays, dt, (
                math.exp(-dt / p.tau_n), math.exp(-dt / p.tau_t), math.exp(-dt / p.tau_p),
                math.exp(-dt / p.tau_w), math.exp(-dt / p.tau_v), math.exp(-p.spool_d * dt)))
        en, et, ep, ew, ev, ek = decay
        gn, gt, gp, gw, gv = 1.0 - en, 1.0 - et, 1.0 - ep, 1.0 - ew, 1.0 - ev
        # speed target: the start curve while starting, else the set point (speed_target, inlined)
        target, starting = ul[U_SP], False
        curve = self.p.start_curve
        if len(ul) > U_TSTART and (mode == 1.0 or mode == 2.0) and curve:
            tau = ul[U_TSTART]
            if 0.0 <= tau < len(curve) - 1:
                i = int(tau)
                c0 = curve[i]
                target = c0 + (curve[i + 1] - c0) * (tau - i)
                starting = tau >= p.deficit_from_s
        nrpr = nr * pr
        fa = p.e1 / nrpr
        base = p.w0 + p.w1 * cmd
        # N (each entry written to F's row and to its H F row; the two are one index for plain F)
        if mode == 0.0 or mode == 6.0:                # unfuelled: spool-down, EGT falls to the inlet
            den = 1.0 + p.spool_c / p.spool_d * n * (1.0 - ek)
            n_next = n * ek / den
            f[a_n_n] = f[b_n_n] = ek / (den * den)
            f[a_n_a] = f[b_n_a] = 0.0
            st = t_in + fa * w + dT
        else:
            sn = target * (1.0 - a) if starting else target
            n_next = sn + (n - sn) * en
            f[a_n_n] = f[b_n_n] = en
            f[a_n_a] = f[b_n_a] = -gn * target if starting else 0.0
            st = p.e0 + p.et * t_in + fa * w + p.eb * ul[U_BLEED] + p.el * ul[U_LOAD] + dT
        # T: s_T = ... + e1 W theta_in / (Nr pr) + dT
        f[a_t_t] = f[b_t_t] = et
        f[a_t_w] = f[b_t_w] = gt * fa
        f[a_t_n] = f[b_t_n] = -gt * fa * w * dnr / nr
        f[a_t_dt] = f[b_t_dt] = gt
        # P: s_P = p0 + p1 Nr + p2 Nr^2 + dP
        sp = p.p0 + (p.p1 + p.p2 * nr) * nr + dP
        f[a_p_p] = f[b_p_p] = ep
        f[a_p_n] = f[b_p_n] = gp * (p.p1 + 2.0 * p.p2 * nr) * dnr
        f[a_p_dp] = f[b_p_dp] = gp
        # W: s_W = (1 + eta)(w0 + w1 cmd)
        sw = (1.0 + eta) * base
        f[a_w_w] = f[b_w_w] = ew
        f[a_w_eta] = f[b_w_eta] = gw * base
        # V: s_V = v0 + v2 Nr^2 + dV
        sv = p.v0 + p.v2 * nr * nr + dV
        f[a_v_v] = f[b_v_v] = ev
        f[a_v_n] = f[b_v_n] = gv * 2.0 * p.v2 * nr * dnr
        f[a_v_dv] = f[b_v_dv] = gv
        return [n_next, st + (t - st) * et, sp + (pp - sp) * ep, sw + (w - sw) * ew, sv + (v - sv) * ev,
                dT, dP, eta, dV, a, xl[IBN]]

    def _prepare_jacobian_target(self, F: np.ndarray) -> None:
        """The memoryview and flat indices f_and_jacobian writes F (or G = [F; H F]) through."""
        n = N_STATE
        if F.shape not in ((n, n), (n + N_MEAS, n)) or F.dtype != np.float64 or not F.flags.c_contiguous:
            raise ValueError("F must be a C-contiguous float64 (n, n) or (n + 5, n) array")
        flat = tuple(r * n + c for r, c in _JAC_ENTRIES)
        if F.shape[0] == n:
            flat_h = flat                               # plain F: the second write is the same entry
        else:
            row_h = {r: n + i for i, r in enumerate(MEAS_ROW)}
            flat_h = tuple(row_h[r] * n + c for r, c in _JAC_ENTRIES)
        self._jac_array, self._jac_view = F, memoryview(F).cast("B").cast("d")
        self._jac_flat, self._jac_flat_h = flat, flat_h

    def steady_state_fast(self, u) -> list[float]:
        """The five physical states of `steady_state(u)` (no health deviation) in closed form:
        N = target, W = w0 + w1 cmd, then T, P, V from their schedules (the fixed point the
        iteration of `steady_state` converges to; one evaluation instead of 50)."""
        p = self.p
        ul = u.tolist() if hasattr(u, "tolist") else list(u)
        mode = ul[U_MODE]
        n = ul[U_SP]
        if len(ul) > U_TSTART and mode in START_MODES and self._curve.size:
            n = self.speed_target(np.asarray(ul, float))[0]
        nr = max(n / p.n_ref, p.nr_min)
        w = p.w0 + p.w1 * ul[U_CMD]
        pr = ul[U_PAMB] / P_STD * T_STD / ul[U_TIN]
        if mode in UNFUELLED_MODES:
            t_base = ul[U_TIN]
        else:
            t_base = p.e0 + p.et * ul[U_TIN] + p.eb * ul[U_BLEED] + p.el * ul[U_LOAD]
        return [n, t_base + p.e1 * w / (nr * pr), p.p0 + p.p1 * nr + p.p2 * nr * nr, w, p.v0 + p.v2 * nr * nr]

    # -- h and H ------------------------------------------------------------------------------
    def h(self, x: np.ndarray) -> np.ndarray:
        """y = h(x) = [N + bN, T, P, W, V]."""
        return self.H @ x

    def jacobian_h(self, x: np.ndarray) -> np.ndarray:
        """H = dh/dx (constant: h is linear in x)."""
        return self.H

    # -- helpers ------------------------------------------------------------------------------
    def steady_state(self, u: np.ndarray, health: np.ndarray | None = None) -> np.ndarray:
        """The fixed point x = f(x, u, dt) for inputs u (found by iterating the schedules)."""
        x = np.zeros(N_STATE)
        if health is not None:
            x[HEALTH] = health
        for _ in range(50):
            x[:5] = self.schedules(x, u)
        return x
