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

A channel that is stale or invalid is left out of that update (never fed as zero); with
no channel left the step is a pure prediction (NIS 0, dof 0).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dposv

from gateway.estimation.model import N_MEAS, N_STATE, ApuModel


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
        self.x = np.asarray(x0, float).copy()
        self.P = np.diag(np.asarray(p0_sigma, float) ** 2)
        self.gate_sigma = float(gate_sigma)
        self.gate_max_consecutive = int(gate_max_consecutive)
        self.dt_min, self.dt_max = float(dt_min), float(dt_max)
        self.t: float | None = None
        self.H = model.jacobian_h(self.x)
        self._I = np.eye(n)
        self.F = np.eye(n)
        self.x_pred = self.x.copy()
        self.P_pred = self.P.copy()
        self.y_pred = np.zeros(m)
        self.innovation = np.full(m, np.nan)
        self.normalized = np.full(m, np.nan)
        self.gated = np.zeros(m, bool)
        self.used = np.zeros(m, bool)
        self.nis = 0.0
        self.dof = 0
        self._gate_run = [0] * m
        self.K = np.zeros((n, 0))

    # ------------------------------------------------------------------------------------------
    def predict(self, u: np.ndarray, dt: float, q_density: np.ndarray | None = None) -> None:
        """x_pred = f(x, u, dt); P_pred = F P F^T + diag(q) dt."""
        F = self.F
        self.x_pred = self.model.f_and_jacobian(F, self.x, u, dt)
        q = self.q_density if q_density is None else q_density
        P = F @ self.P @ F.T
        P.flat[:: N_STATE + 1] += q * dt
        self.P_pred = P

    def update(self, y: np.ndarray, valid: np.ndarray) -> None:
        """Gate, then update with the accepted channels (Joseph form). Fills innovation, NIS."""
        H = self.H
        xp, Pp = self.x_pred, self.P_pred
        y_pred = H @ xp
        self.y_pred = y_pred
        r_full = y - y_pred
        HP = H @ Pp                                   # (m, n)
        S_full = HP @ H.T + self.R                    # innovation covariance of all channels
        s_diag = S_full.diagonal()
        innovation = np.where(valid, r_full, np.nan)
        normalized = innovation / np.sqrt(s_diag)
        # gate per channel (Python loop over 5 channels: cheaper than vector bookkeeping)
        gated = self.gated = np.zeros(N_MEAS, bool)
        used = self.used = np.zeros(N_MEAS, bool)
        run = self._gate_run
        valid_l, norm_l = valid.tolist(), normalized.tolist()
        for i in range(N_MEAS):
            if not valid_l[i]:
                run[i] = 0
                continue
            if abs(norm_l[i]) > self.gate_sigma:
                run[i] += 1
                if run[i] <= self.gate_max_consecutive:
                    gated[i] = True
                    continue
            run[i] = 0
            used[i] = True
        self.innovation, self.normalized = innovation, normalized
        m = int(np.count_nonzero(used))
        self.dof = m
        if m == 0:
            self.x, self.P, self.nis = xp, Pp, 0.0
            return
        if m == N_MEAS:
            Ha, ra, HPa, S, ra_var = H, r_full, HP, S_full, self.r_var
        else:
            idx = np.flatnonzero(used)
            Ha, ra, HPa, ra_var = H[idx], r_full[idx], HP[idx], self.r_var[idx]
            S = S_full[idx][:, idx]
        # one Cholesky solve S [K^T | w] = [H P | r]: K^T = S^-1 H P, w = S^-1 r
        rhs = np.empty((m, N_STATE + 1))
        rhs[:, :N_STATE] = HPa
        rhs[:, N_STATE] = ra
        _, sol, info = dposv(S, rhs, lower=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"innovation covariance not positive definite (info {info})")
        K = sol[:, :N_STATE].T                        # P H^T S^-1
        self.K = K
        self.x = xp + K @ ra
        IKH = self._I - K @ Ha
        self.P = IKH @ Pp @ IKH.T + (K * ra_var) @ K.T      # Joseph form, R diagonal
        self.nis = float(ra @ sol[:, N_STATE])

    def step(self, t: float, y: np.ndarray, valid: np.ndarray, u: np.ndarray,
             q_density: np.ndarray | None = None) -> None:
        """One predict + update at time t (dt from the previous step's t)."""
        if self.t is None:
            dt = 0.0
        else:
            dt = t - self.t
        dt = min(max(dt, self.dt_min), self.dt_max)
        self.t = t
        self.predict(u, dt, q_density)
        self.update(y, valid)

    def std(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.P), 0.0))

