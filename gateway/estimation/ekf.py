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
    K       = P_pred H_a^T S_a^{-1}                 (S_a^{-1} through a Cholesky solve)
    x       = x_pred + K r_a
    P       = (I - K H_a) P_pred (I - K H_a)^T + K R_a K^T          (Joseph form)
    NIS     = r_a^T S_a^{-1} r_a,  dof = m

A channel that is stale or invalid is left out of that update (never fed as zero); with
no channel left the step is a pure prediction (NIS 0, dof 0).
"""

from __future__ import annotations

import numpy as np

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
        self._gate_run = np.zeros(m, int)
        self.K = np.zeros((n, 0))

    # ------------------------------------------------------------------------------------------
    def predict(self, u: np.ndarray, dt: float, q_density: np.ndarray | None = None) -> None:
        """x_pred = f(x, u, dt); P_pred = F P F^T + diag(q) dt."""
        F = self.F
        self.model.fill_jacobian_f(F, self.x, u, dt)
        self.x_pred = self.model.f(self.x, u, dt)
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
        # per-channel innovation variance S_ii = (H P H^T)_ii + R_ii (for gating and normalising)
        HP = H @ Pp
        s_diag = np.einsum("ij,ij->i", HP, H) + self.r_var
        innovation = np.where(valid, r_full, np.nan)
        normalized = innovation / np.sqrt(s_diag)
        over = np.abs(normalized) > self.gate_sigma  # NaN compares False
        run = np.where(over, self._gate_run + 1, 0)
        gated = over & (run <= self.gate_max_consecutive)
        self._gate_run = np.where(gated, run, 0)
        used = valid & ~gated
        self.innovation, self.normalized, self.gated, self.used = innovation, normalized, gated, used
        idx = np.flatnonzero(used)
        m = idx.size
        self.dof = m
        if m == 0:
            self.x, self.P, self.nis = xp, Pp, 0.0
            return
        Ha = H[idx]
        ra = r_full[idx]
        Ra = self.R[np.ix_(idx, idx)]
        PHt = HP[idx].T                       # P H_a^T  (P symmetric)
        S = Ha @ PHt + Ra
        L = np.linalg.cholesky(S)
        # K = P H^T S^-1  ->  K^T = S^-1 H P  (two triangular solves with L)
        Linv = np.linalg.inv(L)               # m <= 5: explicit inverse of a triangle is cheap
        Sinv = Linv.T @ Linv
        K = PHt @ Sinv
        self.K = K
        self.x = xp + K @ ra
        IKH = self._I - K @ Ha
        self.P = IKH @ Pp @ IKH.T + K @ Ra @ K.T
        w = Linv @ ra
        self.nis = float(w @ w)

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

