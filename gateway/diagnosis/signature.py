"""Fault signatures that persist: health-parameter deviations from the unit's own healthy reference.

Why an EKF's innovation alone cannot carry a persistent fault: the filter explains any
lasting discrepancy between y and h(x) by moving its states; after a few time constants
the innovation is white again and the fault is invisible (the pitfall in design.md).

What is done instead:

1. The state carries health parameters theta (EGT offset, oil-pressure offset, fuel
   metering factor, vibration excess, acceleration deficit, speed sensor offset) as random
   walks with small process noise. A fault is a lasting change of one or two of them; the
   filter moves theta, not the physical states, to explain it, and theta stays where the
   fault put it for as long as the fault lasts, because a random walk has no pull back to
   zero. The fault is absorbed into theta, and theta is exactly what the classifier reads.

2. A healthy unit is not the nominal model either (unit-to-unit spread of a few percent,
   mismatch that depends on the operating point), so theta of a healthy unit is not 0.
   The signature is therefore the deviation from a reference learned on this unit::

       s_k = (theta_k - theta_ref_k) / scale
       theta_ref_k = theta_ref_{k-1} + (theta_k - theta_ref_{k-1}) (1 - exp(-dt / tau))

   outside the steady modes (start, shutdown) and for settle_s after entering them,
   theta_ref = theta; for transient_hold_s after a set-point/load/bleed step or a change
   between steady modes theta_ref = theta - c, with c = theta - theta_ref just before the
   step (the mismatch moves with the operating point, the deviation a fault had built up
   is carried across; with carry_over = false the reference follows with tau_ref_transient_s) (the mismatch moves there, and the reference follows it quickly) and
   tau = tau_ref_s (tens of seconds) in steady operation; the reference is frozen while
   the healthy posterior is below freeze_below_healthy (a fault being detected is never
   learned as normal). A fault that starts mid-run is a change over a ramp of seconds:
   fast against tau_ref_s, so it shows in s_k at full size and stays there.
   For the first warmup_s after the first measurement the reference is theta itself (the
   filter converges from its first sample there). accel_deficit has reference 0 (it is only estimated during the start, where a hung
   start is the fault itself).

3. Data quality is a separate observation: a channel whose raw value repeats exactly for
   stuck_samples steps (the noise of a live sensor makes that improbable) is flagged
   stuck and left out of the update, and gives sensor_fault an extra likelihood.
"""

from __future__ import annotations

import math

import numpy as np

from gateway.estimation.model import HEALTH, HEALTH_NAMES, U_BLEED, U_LOAD, U_MODE, U_SP

SIGNATURE_NAMES: tuple[str, ...] = HEALTH_NAMES
I_ACCEL = SIGNATURE_NAMES.index("accel_deficit")
START_MODES = (1.0, 2.0)           # START, ACCEL (gateway.contract.MODES)
STEADY_MODES = (3.0, 4.0, 5.0)     # RUN, LOAD, COOLDOWN (at speed, unloaded)


class SignatureTracker:
    """Keeps theta_ref and turns the EKF's health estimates into the signature s_k."""

    def __init__(self, scale: np.ndarray, tau_ref_s: float, tau_ref_transient_s: float,
                 transient_hold_s: float, setpoint_step_rpm: float, load_step_kw: float,
                 bleed_step_pct: float, freeze_below_healthy: float, warmup_s: float = 5.0,
                 settle_s: float = 5.0, carry_over: bool = True):
        self.scale = np.asarray(scale, float)
        self.tau_ref_s = tau_ref_s
        self.tau_ref_transient_s = tau_ref_transient_s
        self.transient_hold_s = transient_hold_s
        self.steps = np.array([setpoint_step_rpm, load_step_kw, bleed_step_pct])
        self._steps = (float(setpoint_step_rpm), float(load_step_kw), float(bleed_step_pct))
        self._inv_scale = 1.0 / self.scale
        self.freeze_below_healthy = freeze_below_healthy
        self.warmup_s = warmup_s
        self.settle_s = settle_s
        self._t0: float | None = None
        self.reference: np.ndarray | None = None
        self.signature = np.zeros(len(SIGNATURE_NAMES))
        self._u_last: tuple | None = None
        self._mode_last = None
        self._transient_until = -math.inf
        self._settle_until = -math.inf
        self._carry = np.zeros(len(SIGNATURE_NAMES))
        self.carry_over = carry_over
        self.transient = True

    def step(self, t: float, dt: float, x: np.ndarray, u: np.ndarray, p_healthy: float) -> np.ndarray:
        theta = x[HEALTH]
        mode = u[U_MODE]
        sp, load, bleed = float(u[U_SP]), float(u[U_LOAD]), float(u[U_BLEED])
        last = self._u_last
        if last is not None:
            d_sp, d_load, d_bleed = self._steps
            if (abs(sp - last[0]) > d_sp or abs(load - last[1]) > d_load or abs(bleed - last[2]) > d_bleed
                    or mode != self._mode_last):
                if t >= self._transient_until and self.reference is not None:
                    self._carry = theta - self.reference        # the deviation built up before the step
                self._transient_until = t + self.transient_hold_s
                self._u_last = (sp, load, bleed)
        if mode != self._mode_last and mode in STEADY_MODES and self._mode_last not in STEADY_MODES:
            self._settle_until = t + self.settle_s          # just out of the start: theta converging
        if last is None:
            self._u_last = (sp, load, bleed)
        self._mode_last = mode
        steady = mode in STEADY_MODES
        self.transient = t < self._transient_until or not steady
        if self.reference is None:
            self.reference = theta.copy()
            self._t0 = t
        if t - self._t0 < self.warmup_s or not steady or t < self._settle_until:
            # converging from the first sample, or starting / shutting down: the schedules are
            # least exact there and the catalogued faults (but hung_start) are steady-state
            # ones, so the reference follows the health estimates at once
            self.reference[:] = theta
        elif t < self._transient_until and self.carry_over:
            # operating-point step: the mismatch moves with it, so the reference follows theta,
            # less the deviation accumulated before the step (a fault's progress survives it)
            self.reference[:] = theta - self._carry
        elif p_healthy >= self.freeze_below_healthy:
            tau = self.tau_ref_transient_s if self.transient else self.tau_ref_s
            ref = self.reference
            ref += (theta - ref) * (1.0 - math.exp(-dt / tau))
        self.reference[I_ACCEL] = 0.0
        sig = theta - self.reference
        sig *= self._inv_scale
        if sig[I_ACCEL] < 0.0:
            sig[I_ACCEL] = 0.0      # a start faster than the healthy curve is no fault
        self.signature = sig
        return sig
