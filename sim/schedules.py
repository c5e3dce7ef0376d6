"""The ECU's schedules and limiters, one small piece each, chosen by the type file's [ecu] table.

Start set point (start_schedule):
- "plateaus" (default, apu131): the paper's Figure 1 staircase, start_plateaus_rpm from
  start_plateau_times_s on, each held until the next.
- "ramp": a continuous acceleration schedule, the set point piecewise linear through
  (start_ramp_times_s, start_ramp_rpm) and held at the last value.

Acceleration (start fuel) limit (accel_limit_form):
- "table" (default, apu131): W_acc = W(n) * delta / sqrt(theta), W a piecewise-linear table on the
  physical speed (accel_schedule_speed, accel_schedule_fuel_kgh).
- "corrected": W_acc = delta * RU(n / sqrt(theta)), RU a piecewise-linear table in ratio units on the
  corrected speed (accel_ratio_speed_corrected, accel_ratio_fuel_kgh): on a hot day the schedule slides
  to higher physical speed, and it does not grow as 1 / sqrt(theta).

EGT limits (absent: none): in the start a fuel limiter (egt_limit_start_k, egt_limiter_rate_kgh_per_k_s,
egt_limiter_gain_kgh_per_k; EgtLimiter), once available bleed shedding (egt_limit_run_k,
bleed_shed_rate_per_k_s, bleed_restore_rate_per_s; BleedShedder).
"""

from __future__ import annotations

import bisect
from typing import Any

from gateway.errors import UsageError


def interp(xs: list[float], ys: list[float], x: float) -> float:
    """Piecewise-linear y(x) through (xs, ys), held flat beyond the ends."""
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    i = bisect.bisect_right(xs, x) - 1
    return ys[i] + (ys[i + 1] - ys[i]) * (x - xs[i]) / (xs[i + 1] - xs[i])


class PlateauSchedule:
    """Start set point: the staircase, set point i from time i on (rpm)."""

    def __init__(self, e: dict[str, Any]) -> None:
        self.values = [float(x) for x in e["start_plateaus_rpm"]]
        self.times = [float(x) for x in e["start_plateau_times_s"]]
        self.final = self.values[-1]

    def __call__(self, t: float) -> float:
        i = bisect.bisect_right(self.times, t) - 1
        return self.values[max(i, 0)]


class RampSchedule:
    """Start set point: piecewise linear in time through (start_ramp_times_s, start_ramp_rpm), rpm."""

    def __init__(self, e: dict[str, Any]) -> None:
        self.values = [float(x) for x in e["start_ramp_rpm"]]
        self.times = [float(x) for x in e["start_ramp_times_s"]]
        if len(self.times) != len(self.values) or self.times != sorted(self.times):
            raise UsageError("[ecu] start_ramp_times_s must be sorted and as long as start_ramp_rpm")
        self.final = self.values[-1]

    def __call__(self, t: float) -> float:
        return interp(self.times, self.values, t)


def start_schedule(e: dict[str, Any]):
    kind = e.get("start_schedule", "plateaus")
    if kind == "plateaus":
        return PlateauSchedule(e)
    if kind == "ramp":
        return RampSchedule(e)
    raise UsageError(f"[ecu] start_schedule {kind!r}: use plateaus or ramp")


class TableAccelLimit:
    """W_acc(n) * delta / sqrt(theta): the table in ISA kg/h on the physical speed."""

    def __init__(self, e: dict[str, Any], theta: float, delta: float) -> None:
        self.xs = [float(x) for x in e["accel_schedule_speed"]]
        self.ys = [float(x) for x in e["accel_schedule_fuel_kgh"]]
        self.dens = delta / theta ** 0.5

    def isa(self, n: float) -> float:
        """W(n), ISA kg/h."""
        return interp(self.xs, self.ys, n)

    def __call__(self, n: float) -> float:
        return self.isa(n) * self.dens


class CorrectedAccelLimit:
    """delta * RU(n / sqrt(theta)): ratio units (kg/h per unit delta) on the corrected speed."""

    def __init__(self, e: dict[str, Any], theta: float, delta: float) -> None:
        self.xs = [float(x) for x in e["accel_ratio_speed_corrected"]]
        self.ys = [float(x) for x in e["accel_ratio_fuel_kgh"]]
        self.root_theta, self.delta = theta ** 0.5, delta

    def __call__(self, n: float) -> float:
        return self.delta * interp(self.xs, self.ys, n / self.root_theta)


def accel_limit(e: dict[str, Any], theta: float, delta: float):
    kind = e.get("accel_limit_form", "table")
    if kind == "table":
        return TableAccelLimit(e, theta, delta)
    if kind == "corrected":
        return CorrectedAccelLimit(e, theta, delta)
    raise UsageError(f"[ecu] accel_limit_form {kind!r}: use table or corrected")


class EgtLimiter:
    """The start's EGT limiter: a fuel demand min-selected with the governor's (PI in velocity form),

        W_egt(k) = W(k-1) - k_p * (e_k - e_(k-1)) - r * dt * e_k,   e = EGT - EGT_start,   while e_k > 0
        W_egt(k) = infinity (no limit)                                                       while e_k <= 0

    on the ECU's EGT reading, until the APU is available; W(k-1) the fuel commanded on the previous tick.
    Above the limit the command falls at r kg/h per K of excess per second until EGT is back at the limit
    (no offset), the proportional part damping the loop's lags (combustor, probe); at or below it the
    governor has the fuel. The governor's integrator is back-calculated while the limiter has the fuel,
    so the hand-back is bumpless. (Once available, EGT is held by shedding bleed instead: BleedShedder;
    trimming fuel at full load would pull the speed down, and with it the air flow: EGT would rise.)
    """

    def __init__(self, e: dict[str, Any]) -> None:
        self.limit = float(e["egt_limit_start_k"])
        self.rate = float(e["egt_limiter_rate_kgh_per_k_s"])
        self.gain = float(e.get("egt_limiter_gain_kgh_per_k", 0.0))
        self.excess = 0.0   # e on the last tick (0 while at or below the limit)

    @classmethod
    def from_type(cls, e: dict[str, Any]) -> "EgtLimiter | None":
        return cls(e) if "egt_limit_start_k" in e else None

    def demand(self, last_fuel_kgh: float, egt_k: float, dt: float) -> float:
        excess = egt_k - self.limit
        prev, self.excess = self.excess, max(excess, 0.0)
        if excess <= 0.0:
            return float("inf")
        return last_fuel_kgh - self.gain * (excess - prev) - self.rate * dt * excess


class BleedShedder:
    """The running EGT limit: the bleed the ECU applies is the demand times a share s in [0, 1],

        s' = -k * (EGT - EGT_run)     while EGT > EGT_run          (shed bleed, K over the limit)
        s' = +restore                 while EGT < EGT_run - band   (give it back slowly)

    so a hot engine closes the load compressor's vanes (less shaft power, less fuel, lower EGT) and
    holds its speed; with all bleed shed and EGT still over, the EGT trip is the last protection.
    """

    def __init__(self, e: dict[str, Any]) -> None:
        self.limit = float(e["egt_limit_run_k"])
        self.rate = float(e["bleed_shed_rate_per_k_s"])
        self.restore = float(e["bleed_restore_rate_per_s"])
        self.band = float(e.get("bleed_restore_band_k", 10.0))
        self.share = 1.0

    @classmethod
    def from_type(cls, e: dict[str, Any]) -> "BleedShedder | None":
        return cls(e) if "egt_limit_run_k" in e else None

    def apply(self, bleed_pct: float, egt_k: float, dt: float) -> float:
        """The bleed to apply (%) for the demand `bleed_pct` at this EGT reading."""
        if egt_k > self.limit:
            self.share = max(0.0, self.share - self.rate * dt * (egt_k - self.limit))
        elif egt_k < self.limit - self.band:
            self.share = min(1.0, self.share + self.restore * dt)
        return bleed_pct * self.share
