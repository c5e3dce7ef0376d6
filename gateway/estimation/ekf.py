"""Extended Kalman filter over the gateway's APU model (paper eqs. 4-7), made to survive real data.

One step at time t_k with inputs u and a partial measurement y (valid mask)::

    dt      = t_k - t_{k-1}                         (from frame timestamps, clipped to [dt_min, dt_max])
    x_pred  = f(x, u, dt)                           (eq. 5)
    F       = df/dx (x, u, dt)
    P_pred  = F P F^T + Q dt                        (Q: process noise densities per second)
    r       = y - h(x_pred)                         (innovation, eqs. 6-7; valid channels only)
    S       = H P_pred H^T + R                      (innovation covariance)
    gate    : channel i dropped from this update when |r_i| / sqrt(S_ii) > gate_sigma
              (an EMI spike must not drag the state); after gate_max_consecutive drops in a row
              the channel is taken again (a real step is not locked out for ever)
    with the m accepted rows (H_a, r_a, R_a, S_a = H_a P_pred H_a^T + R_a):
    K       = P_pred H_a^T S_a^{-1}                 (LAPACK dposv: Cholesky of S_a, then solves)
    x       = x_pred + K r_a
    P       = (I - K H_a) P_pred (I - K H_a)^T + K R_a K^T          (Joseph form)
    NIS     = r_a^T S_a^{-1} r_a,  dof = m

How it is computed (the same quantities in fewer matrix products: on 11 states numpy's cost is
per call, not per flop). P_pred, H P_pred and S are the blocks of the joint covariance of the
predicted state and the measurement, one product with G = [F; H F] (the model writes F and H F
straight into G)::

    J = cov([x_pred; y]) = G P G^T + [[Q dt, Q dt H^T], [H Q dt, H Q dt H^T + R]]
      = [[P_pred, P_pred H^T], [H P_pred, S]]

and the Joseph form is the quadratic form of J with L = [I | -K] (K's columns at the accepted
channels, zero at the others)::

    L J L^T = P_pred - K H P_pred - P_pred H^T K^T + K S K^T
            = (I - K H) P_pred (I - K H)^T + K R K^T

The updated state comes out of the same product: with v = [x_pred; -r] (zero at the channels left
out) as one more row under L J, [L J; v^T] L^T = [L J L^T; (L v)^T] and L v = x_pred + K r.

NIS needs no second solve: H_a K = I - R_a S_a^-1, so S_a^-1 r_a = R_a^-1 (y_a - H_a x), and
NIS = sum_i r_i (y_i - h_i(x)) / R_ii over the accepted channels.

A channel that is stale or invalid is left out of that update (never fed as zero); with
no channel left the step is a pure prediction (NIS 0, dof 0).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg.lapack import dposv

from gateway.estimation.model import N_MEAS, N_STATE, ApuModel, remember

_ALL_VALID = [True] * N_MEAS
_ALL_CHANNELS = list(range(N_MEAS))


def _h(x: list) -> list:
    """h(x) = [N + bN, T, P, W, V] on the state as a list (ApuModel.h, without numpy)."""
    return [x[0] + x[10], x[1], x[2], x[3], x[4]]

_NONE_GATED = [False] * N_MEAS


def std_of(P: np.ndarray) -> np.ndarray:
    """The state's standard deviations, sqrt(diag P) (a round-off negative as 0)."""
    return np.sqrt(np.maximum(P.diagonal(), 0.0))


class Ekf:
    """The filter's state (x, P) and its last step's by-products, in preallocated arrays."""

    def __init__(self, model: ApuModel, q_density: np.ndarray, r_sigma: np.ndarray, x0: np.ndarray,
                 p0_sigma: np.ndarray, gate_sigma: float = 6.0, gate_max_consecutive: int = 10,
                 dt_min: float = 1e-4, dt_max: float = 1.0):
        n, m = N_STATE, N_MEAS
        self.model = model
        self.q_density = np.asarray(q_density, float).copy()
        self.R = np.diag(np.asarray(r_sigma, float) ** 2)
        self.r_var = np.diag(self.R).copy()
        self.r_var_list = self.r_var.tolist()
        self.x = np.asarray(x0, float).copy()
        self.P = np.diag(np.asarray(p0_sigma, float) ** 2)
        self.gate_sigma = float(gate_sigma)
        self.gate_max_consecutive = int(gate_max_consecutive)
        self.dt_min, self.dt_max = float(dt_min), float(dt_max)
        self.t: float | None = None
        self.H = model.jacobian_h(self.x)
        # G = [F; H F] = [I; H] F, written by the model (F's constant part set here once)
        self._G = np.vstack([np.eye(n), self.H])
        self._xl_pred = self.x.tolist()
        self.J = np.zeros((n + m, n + m))             # joint covariance of [x_pred; y], in place each step
        self._GP = np.zeros((n + m, n))               # G P, in place each step
        # L = [I | -K] (K's columns at the accepted channels); _LJ = [L J; v^T], v = [x_pred; -r]:
        # _LJ L^T = [L J L^T; (L v)^T] = [P; (x_pred + K r)^T], the covariance and the state in one product
        self._L = np.zeros((n, n + m))
        self._L[:, :n] = np.eye(n)
        self._LJ = np.zeros((n + 1, n + m))
        self._views()
        self._y_pred = [0.0] * m
        self._innov = [math.nan] * m
        self._norm = [math.nan] * m
        self._gated = [False] * m
        self._used = [False] * m
        self._sets: dict = {}
        self._q_last = None
        self._Qj_of_dt: dict = {}                     # Q_J(dt) of the current q, per dt (see predict)
        self._Rj = np.zeros((n + m, n + m))           # blockdiag(0, R)
        self._Rj[n:, n:] = self.R
        self.nis = 0.0
        self.dof = 0
        self._gate_run = [0] * m
        self._gating = False                       # some channel's gate run is under way

    # ------------------------------------------------------------------------------------------
    # The hot path spends its time in numpy's per-call overhead (about 0.5 us a call on these tiny
    # arrays), not in arithmetic: the 5-channel bookkeeping (innovation, gate, NIS) is plain Python
    # on lists, and the matrix work is five calls a step (G P G^T, the solve, [L J; v^T] L^T; see
    # the module docstring), on buffers allocated once.

    def __getstate__(self) -> dict:
        """Copies and pickles leave out the views into G, J and L (a copied view would no longer be a
        view of the copy's array); __setstate__ makes them again."""
        state = self.__dict__.copy()
        for name in self._VIEWS:
            del state[name]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._views()

    _VIEWS = ("_GT", "_S", "_HP", "_S_diag", "_L_gain", "_LT", "_LJ_top")

    def _views(self) -> None:
        """Views into the step's buffers, made once: G^T, J's blocks S and H P and S's diagonal, L's
        gain columns, L^T and the top n rows of [L J; v^T]."""
        n = N_STATE
        self._GT = self._G.T
        self._S, self._HP = self.J[n:, n:], self.J[n:, :n]
        self._S_diag = self._S.diagonal()
        self._L_gain = self._L[:, n:]
        self._LT, self._LJ_top = self._L.T, self._LJ[:n]

    @property
    def F(self) -> np.ndarray:
        """df/dx of the last prediction (the top of G)."""
        return self._G[:N_STATE]

    @property
    def x_pred(self) -> np.ndarray:
        return np.array(self._xl_pred)

    @property
    def P_pred(self) -> np.ndarray:
        """The last prediction's covariance (a view of J, valid until the next predict)."""
        return self.J[:N_STATE, :N_STATE]

    @property
    def K(self) -> np.ndarray:
        """The last update's gain P_pred H_a^T S_a^-1, one column per accepted channel."""
        return -self._L_gain[:, [i for i in range(N_MEAS) if self._used[i]]]

    def predict(self, u: np.ndarray, dt: float, q_density: np.ndarray | None = None) -> None:
        """x_pred = f(x, u, dt); J = G P G^T + Q_J(dt), whose blocks are P_pred, H P_pred and S."""
        G = self._G
        self._xl_pred = self.model.f_and_jacobian(G, self.x.tolist(), u, dt)   # x_pred, and G = [F; H F]
        q = self.q_density if q_density is None else q_density
        # Q_J cached per q array (by identity: replace q_density rather than editing it in place) and
        # per dt (model.remember: 16 distinct dt in a 150-s cycle at 50 Hz)
        if q is not self._q_last:
            Hq = self.H * q                            # H diag(q)
            self._Qj_unit = np.block([[np.diag(q), Hq.T], [Hq, np.dot(Hq, self.H.T)]])
            self._q_last = q
            self._Qj_of_dt = {}
        Qj = self._Qj_of_dt.get(dt)
        if Qj is None:
            Qj = self._Qj_unit * dt
            Qj += self._Rj
            remember(self._Qj_of_dt, dt, Qj)
        J = np.dot(np.dot(G, self.P, self._GP), self._GT, self.J)    # into buffers: ~0.8 us less a product
        J += Qj

    def _channel_set(self, used: tuple) -> tuple:
        """Constants of one set of accepted channels: (their indices as a list, R_a's diagonal, the
        mask of J's measurement rows [H P | S] that keeps the accepted rows of H P and the accepted
        rows and columns of S, the identity at the channels left out)."""
        c = self._sets.get(used)
        if c is None:
            a = np.asarray(used, float)
            idx = np.flatnonzero(used)
            keep = np.hstack([np.repeat(a[:, None], N_STATE, axis=1), np.outer(a, a)])
            c = (idx.tolist(), self.r_var[idx].tolist(), keep, np.diag(1.0 - a))
            self._sets[used] = c
        return c

    def _gate(self, yl: list, vl: list, y_pred: list, s_diag: list) -> tuple:
        """Innovation, normalised innovation, gated and used flags per channel, and the accepted
        innovations; a channel gated gate_max_consecutive times in a row is taken again."""
        nan = math.nan
        innov, norm, gated, used, r_used = [nan] * N_MEAS, [nan] * N_MEAS, [False] * N_MEAS, [False] * N_MEAS, []
        run, gate, gmax, sqrt = self._gate_run, self.gate_sigma, self.gate_max_consecutive, math.sqrt
        for i in range(N_MEAS):
            if not vl[i]:
                run[i] = 0
                continue
            r = yl[i] - y_pred[i]
            z = r / sqrt(s_diag[i])
            innov[i] = r
            norm[i] = z
            if z > gate or z < -gate:
                run[i] += 1
                if run[i] <= gmax:
                    gated[i] = True
                    continue
            run[i] = 0
            used[i] = True
            r_used.append(r)
        self._gating = any(run)
        return innov, norm, gated, used, r_used

    def update(self, y, valid) -> None:
        """Gate, then update with the accepted channels (Joseph form as L J L^T). Fills innovation, NIS."""
        n = N_STATE
        J = self.J
        s_diag = self._S_diag.tolist()                # S_ii
        xl = self._xl_pred
        yl = y.tolist() if isinstance(y, np.ndarray) else list(y)              # plain floats and bools
        vl = valid.tolist() if isinstance(valid, np.ndarray) else list(valid)
        y_pred = _h(xl)
        if vl == _ALL_VALID and not self._gating:
            # the usual step: every channel valid and none held by the gate, written out for the five
            # channels (comprehensions over five items cost more than their arithmetic)
            y0, y1, y2, y3, y4 = yl
            r0, r1, r2, r3, r4 = y0 - y_pred[0], y1 - y_pred[1], y2 - y_pred[2], y3 - y_pred[3], y4 - y_pred[4]
            sqrt, gate = math.sqrt, self.gate_sigma
            z0, z1, z2, z3, z4 = r0 / sqrt(s_diag[0]), r1 / sqrt(s_diag[1]), r2 / sqrt(s_diag[2]), \
                r3 / sqrt(s_diag[3]), r4 / sqrt(s_diag[4])
            if (-gate <= z0 <= gate and -gate <= z1 <= gate and -gate <= z2 <= gate and -gate <= z3 <= gate
                    and -gate <= z4 <= gate):
                self._y_pred, self._innov, self._norm = y_pred, [r0, r1, r2, r3, r4], [z0, z1, z2, z3, z4]
                self._gated, self._used, self.dof = _NONE_GATED, _ALL_VALID, N_MEAS
                self._correct(self._S, self._HP, xl + [-r0, -r1, -r2, -r3, -r4])
                xn = self.x.tolist()
                v0, v1, v2, v3, v4 = self.r_var_list
                self.nis = (r0 * (y0 - xn[0] - xn[10]) / v0 + r1 * (y1 - xn[1]) / v1 + r2 * (y2 - xn[2]) / v2
                            + r3 * (y3 - xn[3]) / v3 + r4 * (y4 - xn[4]) / v4)
                return
        innov, norm, gated, used, r_used = self._gate(yl, vl, y_pred, s_diag)
        self._y_pred, self._innov, self._norm, self._gated, self._used = y_pred, innov, norm, gated, used
        m = len(r_used)
        self.dof = m
        if m == 0:
            self.x, self.P, self.nis = np.array(xl), J[:n, :n].copy(), 0.0   # J is reused: a copy
            return
        v = xl + [-r if u else 0.0 for r, u in zip(innov, used)]
        if m == N_MEAS:
            idx, r_var_a = _ALL_CHANNELS, self.r_var_list
            self._correct(self._S, self._HP, v)
        else:
            # a partial set: S with the rows and columns of the channels left out replaced by the
            # identity's, and their rows of H P by zeros. The solve then gives S_a^-1 H_a P at the
            # accepted rows and exactly zero at the others: K's columns there are zero
            idx, r_var_a, keep, ident = self._channel_set(tuple(used))
            rows = J[n:] * keep                       # [H P | S] of the accepted rows and columns
            S = rows[:, n:]
            S += ident
            self._correct(S, rows[:, :n], v)
        post = _h(self.x.tolist())                   # h(x) after the update
        self.nis = sum([r * (yl[i] - post[i]) / rv for r, i, rv in zip(r_used, idx, r_var_a)])

    def _correct(self, S: np.ndarray, HP: np.ndarray, v: list) -> None:
        """K^T = S^-1 H P by one Cholesky solve (LAPACK dposv), then P and x from one product:
        the Joseph form L J L^T with L = [I | -K] (K zero at the rows of S left out), and the state
        as the last row of [L J; v^T] L^T, v = [x_pred; -r] (see _LJ in __init__)."""
        n = N_STATE
        _, KT, info = dposv(S, HP, lower=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"innovation covariance not positive definite (info {info})")
        np.negative(KT.T, self._L_gain)
        LJ = self._LJ
        np.dot(self._L, self.J, self._LJ_top)
        LJ[n] = v
        out = np.dot(LJ, self._LT)
        self.P = out[:n]
        self.x = out[n]

    @property
    def step_lists(self) -> tuple:
        """(y_pred, innovation, normalized, gated) of the last update as the lists the filter keeps
        (new lists every update: a caller may hold them; do not modify)."""
        return self._y_pred, self._innov, self._norm, self._gated

    # by-products of the last update as arrays (built on demand: the hot path keeps lists)
    @property
    def y_pred(self) -> np.ndarray:
        return np.array(self._y_pred)

    @property
    def innovation(self) -> np.ndarray:
        return np.array(self._innov)

    @property
    def normalized(self) -> np.ndarray:
        return np.array(self._norm)

    @property
    def gated(self) -> np.ndarray:
        return np.array(self._gated)

    @property
    def used(self) -> np.ndarray:
        return np.array(self._used)

    def step(self, t: float, y: np.ndarray, valid: np.ndarray, u: np.ndarray,
             q_density: np.ndarray | None = None) -> None:
        """One predict + update at time t (dt from the previous step's t)."""
        dt = 0.0 if self.t is None else t - self.t
        if dt < self.dt_min:
            dt = self.dt_min
        elif dt > self.dt_max:
            dt = self.dt_max
        self.t = t
        self.predict(u, dt, q_density)
        self.update(y, valid)

    def std(self) -> np.ndarray:
        return std_of(self.P)

