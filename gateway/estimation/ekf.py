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
predicted state and the measurement, one product with G = [F; H F]::

    J = cov([x_pred; y]) = G P G^T + [[Q dt, Q dt H^T], [H Q dt, H Q dt H^T + R]]
      = [[P_pred, P_pred H^T], [H P_pred, S]]

and the Joseph form is the quadratic form of J with L = [I | -K] (K's columns at the accepted
channels, zero at the others)::

    L J L^T = P_pred - K H P_pred - P_pred H^T K^T + K S K^T
            = (I - K H) P_pred (I - K H)^T + K R K^T

NIS needs no second solve: H_a K = I - R_a S_a^-1, so S_a^-1 r_a = R_a^-1 (y_a - H_a x), and
NIS = sum_i r_i (y_i - h_i(x)) / R_ii over the accepted channels.

A channel that is stale or invalid is left out of that update (never fed as zero); with
no channel left the step is a pure prediction (NIS 0, dof 0).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg.lapack import dposv

from gateway.estimation.model import N_MEAS, N_STATE, ApuModel

_ALL_VALID = [True] * N_MEAS
_NONE_GATED = [False] * N_MEAS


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
        self.F = np.eye(n)                            # its own array: item writes into a view cost more
        self._G = np.zeros((n + m, n))                # G = [F; H F] = [I; H] F
        self._IH = np.vstack([np.eye(n), self.H])
        self._L = np.zeros((n, n + m))                # [I | -K]
        self._L[:, :n] = np.eye(n)
        self.x_pred = self.x.copy()
        self.J = np.zeros((n + m, n + m))             # joint covariance of [x_pred; y]
        self.P_pred = self.P.copy()
        self._y_pred = [0.0] * m
        self._innov = [math.nan] * m
        self._norm = [math.nan] * m
        self._gated = [False] * m
        self._used = [False] * m
        self._sets: dict = {}
        self._q_last = None
        self._dt_last = None
        self._Rj = np.zeros((n + m, n + m))           # blockdiag(0, R)
        self._Rj[n:, n:] = self.R
        self.nis = 0.0
        self.dof = 0
        self._gate_run = [0] * m
        self._gating = False                       # some channel's gate run is under way
        self.K = np.zeros((n, 0))

    # ------------------------------------------------------------------------------------------
    # The hot path spends its time in numpy's per-call overhead (about 0.5 us a call on these tiny
    # arrays), not in arithmetic: the 5-channel bookkeeping (innovation, gate, NIS) is plain Python
    # on lists, and the matrix work is five products a step (G P G^T, the solve, L J L^T; see the
    # module docstring), on buffers allocated once.

    def predict(self, u: np.ndarray, dt: float, q_density: np.ndarray | None = None) -> None:
        """x_pred = f(x, u, dt); J = G P G^T + Q_J(dt), whose blocks are P_pred, H P_pred and S."""
        n = N_STATE
        G, F = self._G, self.F
        self.x_pred = self.model.f_and_jacobian(F, self.x, u, dt)
        np.dot(self._IH, F, out=G)
        q = self.q_density if q_density is None else q_density
        # Q_J cached per q array (by identity: replace q_density rather than editing it in place) and dt
        if q is not self._q_last:
            Hq = self.H * q                            # H diag(q)
            self._Qj_unit = np.block([[np.diag(q), Hq.T], [Hq, np.dot(Hq, self.H.T)]])
            self._q_last, self._dt_last = q, None
        if dt != self._dt_last:
            self._Qj = self._Qj_unit * dt
            self._Qj += self._Rj
            self._dt_last = dt
        J = np.dot(np.dot(G, self.P), G.T)
        J += self._Qj
        self.J = J
        self.P_pred = J[:n, :n]

    def _channel_set(self, used: tuple) -> tuple:
        """Constants of one set of accepted channels: (their indices as a list, their columns in J and
        L, the index of S_a in J, R_a's diagonal)."""
        c = self._sets.get(used)
        if c is None:
            idx = np.flatnonzero(used)
            cols = N_STATE + idx
            c = (idx.tolist(), cols, np.ix_(cols, cols), self.r_var[idx].tolist())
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
        xp, J = self.x_pred, self.J
        s_diag = J.diagonal()[n:].tolist()            # S_ii
        xl = xp.tolist()
        yl = y if isinstance(y, list) else y.tolist()
        vl = valid if isinstance(valid, list) else valid.tolist()
        y_pred = [xl[0] + xl[10], xl[1], xl[2], xl[3], xl[4]]     # h(x) = [N + bN, T, P, W, V]
        gate, sqrt = self.gate_sigma, math.sqrt
        if vl == _ALL_VALID and not self._gating:
            # the usual step: every channel valid and none held by the gate; one test for all five
            innov = [a - b for a, b in zip(yl, y_pred)]
            norm = [r / sqrt(v) for r, v in zip(innov, s_diag)]
            if max(norm) <= gate and min(norm) >= -gate:
                gated, used, r_used = _NONE_GATED, _ALL_VALID, innov
            else:
                innov, norm, gated, used, r_used = self._gate(yl, vl, y_pred, s_diag)
        else:
            innov, norm, gated, used, r_used = self._gate(yl, vl, y_pred, s_diag)
        self._y_pred, self._innov, self._norm, self._gated, self._used = y_pred, innov, norm, gated, used
        m = len(r_used)
        self.dof = m
        if m == 0:
            self.x, self.P, self.nis = xp, self.P_pred.copy(), 0.0
            return
        L = self._L
        if m == N_MEAS:
            idx, r_var_a = None, self.r_var_list
            HPa, S = J[n:, :n], J[n:, n:]
        else:                                         # a partial set: its rows of H P and S
            idx, cols, cols2, r_var_a = self._channel_set(tuple(used))
            HPa, S = J[cols, :n], J[cols2]
        # K^T = S^-1 H P by one Cholesky solve (LAPACK dposv)
        _, KT, info = dposv(S, HPa, lower=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"innovation covariance not positive definite (info {info})")
        K = KT.T                                      # P H^T S^-1
        self.K = K
        x = xp + np.dot(r_used, KT)                   # x_pred + K r
        self.x = x
        # Joseph form as L J L^T, L = [I | -K] (zero columns for the channels left out)
        if idx is None:
            np.negative(K, out=L[:, n:])
        else:
            L[:, n:] = 0.0
            L[:, cols] = -K
        self.P = np.dot(np.dot(L, J), L.T)
        xn = x.tolist()
        post = [xn[0] + xn[10], xn[1], xn[2], xn[3], xn[4]]      # h(x) after the update
        if idx is None:
            nis = sum([r * (a - b) / v for r, a, b, v in zip(r_used, yl, post, r_var_a)])
        else:
            nis = sum([r * (yl[i] - post[i]) / v for r, i, v in zip(r_used, idx, r_var_a)])
        self.nis = nis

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
        return np.sqrt(np.maximum(self.P.diagonal(), 0.0))

