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
   is carried across; with carry_over = false the reference follows with tau_ref_transient_s) and
   tau = tau_ref_s (tens of seconds) in steady operation; the reference is frozen while
   the healthy posterior is below freeze_below_healthy (a fault being detected is never
   learned as normal). A fault that starts mid-run is a change over a ramp of seconds:
   fast against tau_ref_s, so it shows in s_k at full size and stays there.
   For the first warmup_s after the first measurement the reference is theta itself (the
   filter converges from its first sample there). accel_deficit has reference 0 (it is only
   estimated during the start, where a hung start is the fault itself).

   Operating-point model (op_predict_max > 0): following the health estimates through a hold
   absorbs whatever a fault's ramp added during it. So over steady, healthy samples outside the
   holds the health estimates are also fitted as theta ~ C phi, phi = [1, L/100, B/100] (least
   squares, sums of phi phi^T and phi theta^T); when a hold ends and the samples seen span the
   step (d^T Cov(phi)^-1 d <= op_predict_max, d the change of [L, B]/100), the reference becomes
   theta_ref(before the step) + C (phi_now - phi_before): the mismatch's move is predicted, the
   fault's progress during the hold shows. A step outside what was seen keeps the followed value.

   Load and bleed steps at governed speed (op_predict or not): the reference of each component
   follows with its own time constant tau_ref_hold_s during such a hold (fast for egt_offset and
   speed_offset, which the step moves; slow for the speed-scheduled oil_offset and vib_excess and for
   fuel_metering, a delivered/commanded ratio that it does not), so a fault ramping during the step
   still shows in those; a hold with a speed set-point change follows with tau_ref_transient_s
   everywhere. `in_hold` tells the diagnoser that the signature is in such a hold (it weighs the
   classifier's evidence less there: the health estimates are still converging to the new
   operating point).

   Fuel command quantisation (fuel_command_resolution_pct = res > 0): FuelCommand arrives in steps of
   res %, and fuel_metering = W / (w0 + w1 cmd_q) - 1 carries the quantisation error of cmd_q, up to
   res / (2 cmd) either way, constant while the command sits in one step and jumping by about
   res / cmd when the governor's command crosses a step. Two operating points, or the two sides of a
   crossing, differ by up to res / (cmd - res / 2) with no fault, so the fuel_metering signature has that
   dead zone::

       s_fuel <- sign(s_fuel) max(0, |s_fuel| - res / ((cmd - res / 2) scale_fuel))

3. The seventh component, fuel_excess = (W - W_ref) / scale, W the EKF's estimate of the delivered fuel flow
   (its fuel_flow state) in kg/h, tells a biased EGT sensor from a real overtemp, which the health
   parameters alone cannot: both move egt_offset only. The physics: an overtemp (turbine damage, a worn
   nozzle, a hot section losing efficiency) means the turbine extracts less shaft work from the same fuel;
   the speed governor answers with more fuel until the shaft work is back, and the heat that was not
   extracted leaves in the exhaust. Fuel added and EGT excess both scale with the lost work, so their ratio
   is about constant over the operating points (in the bench plant ~0.12 kg/h per K of the EGT offset the
   model leaves unexplained: 0.05 % fuel per K over a fuel flow of ~190 kg/h at full power, ~80 % of the
   excess not explained by the model's fuel-air term). A biased or drifting EGT sensor changes the reading
   only: no work is lost, the governor does not move, fuel_excess stays 0. The classifier's egt_overtemp
   direction therefore has a fuel_excess part ([classifier] overtemp_fuel_coupling) and the EGT sensor
   direction none. It also separates a fuel-flow sensor bias (the EKF's fuel flow follows the biased
   reading) from a metering fault (the governor re-trims the command, the delivered fuel is unchanged).
   The rest of the signature is untouched by it (fuel_metering, the delivered/commanded ratio, is another
   quantity: an overtemp raises command and delivery together).

   The fuel flow is set by the operating point (a generator-load or bleed step moves it by tens of kg/h,
   the governor settles over seconds), unlike the health parameters, which the model already refers to
   the operating point. So through every steady-mode hold its reference is the fuel flow less the deviation
   carried from before the step, whatever P(healthy): a frozen reference (a fault being detected) would
   otherwise turn each later step into a fuel excess, while the carry keeps a fault's excess across the
   step. The carried deviation is the one fuel_carry_lookback_s before the step is seen (APU_Control with
   load and bleed comes every 50 ms, the fuel flow every 10 ms: the governor's answer shows first).
   When the hold ends, the operating-point model (op_predict_max > 0) moves it to what the new point
   implies, as it does the others, and also while a fault is being detected (the others then stay frozen):
   at governed speed the fuel flow is a function of load and bleed, so a fault's fuel excess that the carry
   took in during the hold shows again. In steady operation it follows with tau_ref_s and is frozen with the
   others while a fault is being detected. A fault that starts within a hold and is detected before the
   hold ends (a step-like sensor bias) is isolated without its fuel part.

4. Data quality is a separate observation: a channel whose raw value repeats exactly for
   stuck_samples steps (the noise of a live sensor makes that improbable) is flagged
   stuck and left out of the update, and gives sensor_fault an extra likelihood.

What nothing here separates: an oil-pressure sensor reading low from a real oil pressure drop (a real drop
also warms the oil, 0.05 degC per kPa in the bench plant, but through the oil's ~40 s thermal lag, far
slower than the detection, and a load step moves the oil temperature as much), and a vibration sensor
reading high from real high vibration at the constant governed speed (the real one grows with speed^2, a
bias does not; the speed only changes in the start and the shutdown). The prior decides those.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from gateway.estimation.model import HEALTH, HEALTH_NAMES, IW, U_BLEED, U_CMD, U_LOAD, U_MODE, U_SP, remember

# the health parameters, then the delivered fuel flow (the EKF's fuel_flow state) against its reference
SIGNATURE_NAMES: tuple[str, ...] = HEALTH_NAMES + ("fuel_excess",)
N_HEALTH = len(HEALTH_NAMES)
I_ACCEL = SIGNATURE_NAMES.index("accel_deficit")
START_MODES = (1.0, 2.0)           # START, ACCEL (gateway.contract.MODES)
STEADY_MODES = (3.0, 4.0, 5.0)     # RUN, LOAD, COOLDOWN (at speed, unloaded)


# The per-step arithmetic on the 7 components, written out. On lists of 7 floats a comprehension's call,
# zip and iteration cost CPython 3.11 more than its arithmetic (and about as much as numpy's per-call
# overhead on 7-element arrays); each expression is evaluated as numpy evaluated it elementwise before
# (the same operations in the same order, so the same float64 bits). A length other than 7 fails to unpack.

def _follow(theta: list, ref: list, gains: list) -> list:
    """ref + (theta - ref) g per component, a gain each."""
    a0, a1, a2, a3, a4, a5, a6 = theta
    r0, r1, r2, r3, r4, r5, r6 = ref
    g0, g1, g2, g3, g4, g5, g6 = gains
    return [r0 + (a0 - r0) * g0, r1 + (a1 - r1) * g1, r2 + (a2 - r2) * g2, r3 + (a3 - r3) * g3,
            r4 + (a4 - r4) * g4, r5 + (a5 - r5) * g5, r6 + (a6 - r6) * g6]


def _scaled_deviation(theta: list, ref: list, inv_scale: list) -> list:
    """(theta - ref) / scale per component, as (theta - ref) * (1 / scale)."""
    a0, a1, a2, a3, a4, a5, a6 = theta
    r0, r1, r2, r3, r4, r5, r6 = ref
    c0, c1, c2, c3, c4, c5, c6 = inv_scale
    return [(a0 - r0) * c0, (a1 - r1) * c1, (a2 - r2) * c2, (a3 - r3) * c3,
            (a4 - r4) * c4, (a5 - r5) * c5, (a6 - r6) * c6]


class SignatureTracker:
    """Keeps theta_ref and turns the EKF's health estimates into the signature s_k."""

    def __init__(self, scale: np.ndarray, tau_ref_s: float, tau_ref_transient_s: float,
                 transient_hold_s: float, setpoint_step_rpm: float, load_step_kw: float,
                 bleed_step_pct: float, freeze_below_healthy: float, warmup_s: float = 5.0,
                 settle_s: float = 5.0, carry_over: bool = True, op_predict_max: float = 0.0,
                 op_learn_p_healthy: float = 0.9, fuel_command_resolution_pct: float = 0.0,
                 tau_ref_hold_s=None, fuel_carry_lookback_s: float = 0.0):
        self.scale = np.asarray(scale, float)
        self.tau_ref_s = tau_ref_s
        self.tau_ref_transient_s = tau_ref_transient_s
        self.transient_hold_s = transient_hold_s
        self.steps = np.array([setpoint_step_rpm, load_step_kw, bleed_step_pct])
        self._steps = (float(setpoint_step_rpm), float(load_step_kw), float(bleed_step_pct))
        # step() works on plain Python lists of the 7 components: numpy's per-call overhead dominates on
        # arrays this small, and + - * / on Python floats give the same float64 bits as numpy's elementwise ones
        self._inv_scale = (1.0 / self.scale).tolist()
        self.freeze_below_healthy = freeze_below_healthy
        self.warmup_s = warmup_s
        self.settle_s = settle_s
        self._t0: float | None = None
        self._ref: list | None = None        # theta_ref (the `reference` property gives it as an array)
        self.signature = np.zeros(len(SIGNATURE_NAMES))
        self._u_last: tuple | None = None
        self._mode_last = None
        self._transient_until = -math.inf
        self._settle_until = -math.inf
        self._carry = [0.0] * len(SIGNATURE_NAMES)
        self.carry_over = carry_over
        self.transient = True
        # operating-point model of the healthy health parameters: theta ~ C phi, phi = [1, L/100, B/100],
        # accumulated (sum phi phi^T, sum phi theta^T) over steady, healthy samples outside the holds
        self.op_predict_max = float(op_predict_max)
        self.op_learn_p_healthy = float(op_learn_p_healthy)
        self._A = [[0.0] * 3 for _ in range(3)]                        # sum of phi phi^T (lists: see step)
        self._Bm = [[0.0] * len(SIGNATURE_NAMES) for _ in range(3)]     # sum of phi theta^T
        self._n = 0
        self._k = 0
        self._pre: tuple | None = None       # (phi, reference list) just before the last step
        self.in_hold = False                 # a steady-mode operating-point hold (not the start)
        # per component, the reference's time constant in a hold whose speed set point did not change
        # (a load or bleed step at governed speed moves the EGT mismatch and the speed offset, not the
        # speed-scheduled oil pressure and vibration nor the delivered/commanded fuel ratio)
        self.tau_ref_hold_s = (np.full(len(SIGNATURE_NAMES), float(tau_ref_transient_s)) if tau_ref_hold_s is None
                               else np.asarray(tau_ref_hold_s, float))
        self._hold_speed = False             # the current hold includes a speed set-point change
        self._dz_cmd = -1.0                  # the command the fuel dead zone self._dz was computed for
        self._dz = 0.0
        self._hold_gains: dict = {}          # dt -> 1 - exp(-dt / tau_ref_hold_s), per component
        self.fuel_command_resolution_pct = float(fuel_command_resolution_pct)
        self._i_fuel = SIGNATURE_NAMES.index("fuel_metering")
        self._fuel_scale = float(self.scale[self._i_fuel])
        # (t, fuel_excess deviation) over the last fuel_carry_lookback_s: the fuel carried across a step is the
        # deviation from before the governor began answering it (the step reaches us one APU_Control cycle late)
        self.fuel_carry_lookback_s = float(fuel_carry_lookback_s)
        self._fuel_hist: deque = deque()

    def settled(self, t: float) -> bool:
        """In a steady mode, past the warm-up and the settling after the start, outside an operating-point
        hold: the health estimates describe this operating point (after the last step's own)."""
        return (not self.transient and self._t0 is not None and t - self._t0 >= self.warmup_s
                and t >= self._settle_until)

    @property
    def reference(self) -> np.ndarray | None:
        """theta_ref as a new float64 array (None before the first step); the tracker keeps it as a list."""
        return None if self._ref is None else np.array(self._ref)

    def step(self, t: float, dt: float, x: np.ndarray, u, p_healthy: float) -> np.ndarray:
        """u: the inputs as a list or an array (read, not kept). Returns the signature, a new array."""
        xl = x.tolist()
        theta = xl[HEALTH]                  # health parameters + delivered fuel flow, this step
        theta.append(xl[IW])
        ul = u if type(u) is list else u.tolist()   # plain floats: cheaper than numpy scalars here
        mode = ul[U_MODE]
        sp, load, bleed = ul[U_SP], ul[U_LOAD], ul[U_BLEED]
        last = self._u_last
        ref = self._ref
        if ref is not None:
            h = self._fuel_hist
            h.append((t, theta[N_HEALTH] - ref[N_HEALTH]))
            lb = t - self.fuel_carry_lookback_s
            while len(h) > 1 and h[1][0] <= lb:
                h.popleft()
        if last is not None:
            d_sp, d_load, d_bleed = self._steps
            if (abs(sp - last[0]) > d_sp or abs(load - last[1]) > d_load or abs(bleed - last[2]) > d_bleed
                    or mode != self._mode_last):
                if t >= self._transient_until:
                    self._hold_speed = False
                if abs(sp - last[0]) > d_sp:
                    self._hold_speed = True
                if t >= self._transient_until and ref is not None:
                    # the deviation built up before the step
                    self._carry = [a - r for a, r in zip(theta, ref)]
                    self._carry[N_HEALTH] = self._fuel_hist[0][1]
                    self._pre = (np.array([1.0, last[1] / 100.0, last[2] / 100.0]), list(ref))
                self._transient_until = t + self.transient_hold_s
                self._u_last = (sp, load, bleed)
        if mode != self._mode_last and mode in STEADY_MODES and self._mode_last not in STEADY_MODES:
            self._settle_until = t + self.settle_s          # just out of the start: theta converging
        if last is None:
            self._u_last = (sp, load, bleed)
        self._mode_last = mode
        steady = mode in STEADY_MODES
        self.transient = t < self._transient_until or not steady
        # a steady-mode hold ended with this sample: the operating-point model may move the reference
        hold_ended = self.in_hold and not self.transient and self.op_predict_max > 0.0
        if ref is None:
            ref = list(theta)
            self._t0 = t
        if t - self._t0 < self.warmup_s or not steady or t < self._settle_until:
            # converging from the first sample, or starting / shutting down: the schedules are
            # least exact there and the catalogued faults (but hung_start) are steady-state
            # ones, so the reference follows the health estimates at once
            ref = list(theta)
        elif t < self._transient_until and self.carry_over:
            # operating-point step: the mismatch moves with it, so the reference follows theta,
            # less the deviation accumulated before the step (a fault's progress survives it)
            ref = [a - c for a, c in zip(theta, self._carry)]
        elif p_healthy >= self.freeze_below_healthy:
            if hold_ended:
                self._predicted_shift(load, bleed)       # the reference the operating point implies
                ref = self._ref
            if self.transient and not self._hold_speed:
                gain = self._hold_gains.get(dt)          # per dt (model.remember)
                if gain is None:
                    gain = remember(self._hold_gains, dt, (1.0 - np.exp(-dt / self.tau_ref_hold_s)).tolist())
                ref = _follow(theta, ref, gain)
            else:
                tau = self.tau_ref_transient_s if self.transient else self.tau_ref_s
                ref = _follow(theta, ref, [1.0 - math.exp(-dt / tau)] * len(theta))
        elif hold_ended:
            # a hold ends while a fault is being detected: the health references stay frozen, the fuel flow's
            # moves to what the new operating point implies (it carried the fuel through the hold, and with
            # it any excess a fault built up meanwhile)
            self._predicted_shift(load, bleed, fuel_only=True)
            ref = self._ref
        # (every branch above left ref a list of its own or self._ref unchanged: it may be written in place)
        if steady and t < self._transient_until and t - self._t0 >= self.warmup_s and t >= self._settle_until:
            # the delivered fuel is set by the operating point (a load or bleed step moves it by tens of kg/h,
            # the governor's response takes seconds), so a frozen reference would turn every step into a fuel
            # excess: through a hold its reference is the fuel flow less the deviation built up before the
            # step, whatever P(healthy) (a fault's fuel excess is carried over, not absorbed)
            ref[N_HEALTH] = theta[N_HEALTH] - self._carry[N_HEALTH]
        if steady and not self.transient and self.op_predict_max > 0.0 and p_healthy >= self.op_learn_p_healthy \
                and t - self._t0 >= self.warmup_s and t >= self._settle_until:
            self._k += 1
            if self._k % 5 == 0:                           # every 5th sample: they are correlated anyway
                # A += phi phi^T, Bm += phi theta^T, element by element (the same products and sums
                # as numpy's outer and +=, without four numpy calls for 30 numbers)
                phi = (1.0, load / 100.0, bleed / 100.0)
                for a_row, b_row, pi in zip(self._A, self._Bm, phi):
                    for j, pj in enumerate(phi):
                        a_row[j] += pi * pj
                    for j, th in enumerate(theta):
                        b_row[j] += pi * th
                self._n += 1
        self.in_hold = steady and self.transient
        ref[I_ACCEL] = 0.0
        self._ref = ref
        sig = _scaled_deviation(theta, ref, self._inv_scale)
        if sig[I_ACCEL] < 0.0:
            sig[I_ACCEL] = 0.0      # a start faster than the healthy curve is no fault
        res = self.fuel_command_resolution_pct
        if res > 0.0:
            cmd = ul[U_CMD]
            if cmd > res:
                # FuelCommand arrives quantised: eta = W / (w0 + w1 cmd_q) - 1 carries the quantisation
                # error of cmd_q (up to res / (2 cmd) either way), a constant for as long as the command
                # sits in one step, a jump of res / (cmd - res / 2) when it crosses one (measured from
                # either side); two operating points differ by up to that much: it is no fault
                if cmd != self._dz_cmd:
                    self._dz_cmd = cmd
                    self._dz = res / ((cmd - 0.5 * res) * self._fuel_scale)
                dz = self._dz
                i = self._i_fuel
                v = sig[i]
                if v > dz:
                    sig[i] = v - dz
                elif v < -dz:
                    sig[i] = v + dz
                else:
                    sig[i] = 0.0
        sig = np.array(sig)         # a new array each step: the step records keep it
        self.signature = sig
        return sig

    def _predicted_shift(self, load: float, bleed: float, fuel_only: bool = False) -> None:
        """reference = reference before the step + C (phi_now - phi_before), when the healthy samples seen
        so far span the step's direction: d^T Cov(phi)^-1 d <= op_predict_max (d = the change of [L, B]/100);
        otherwise the reference keeps what it followed during the hold (the change is absorbed). fuel_only:
        only the fuel_excess reference moves."""
        if self._pre is None or self._n < 20:
            return
        phi_pre, ref_pre = self._pre
        ref_pre = np.array(ref_pre)
        phi = np.array([1.0, load / 100.0, bleed / 100.0])
        n = self._n
        A, Bm = np.array(self._A), np.array(self._Bm)
        mean = A[0] / n
        cov = A[1:, 1:] / n - np.outer(mean[1:], mean[1:])
        d = phi[1:] - phi_pre[1:]
        try:
            v = float(d @ np.linalg.solve(cov + 1e-6 * np.eye(2), d))
            C = np.linalg.solve(A + 1e-6 * np.eye(3), Bm)      # (3, n_theta)
        except np.linalg.LinAlgError:
            return
        if v <= self.op_predict_max:
            shifted = ref_pre + (phi - phi_pre) @ C
            if fuel_only:                        # a fault is being detected: the health references stay
                self._ref[N_HEALTH] = shifted.item(N_HEALTH)
            else:
                self._ref = shifted.tolist()
