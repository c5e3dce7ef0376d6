"""The ECU's control software: start sequence, speed governor, starter, load gating, shutdown.

Runs at the ECU's 10 ms task rate on the ECU's own (lagged, noise-free) speed pickup.

Start (the paper's Figure 1): set points 10,100 rpm from 0 s (cranking on the
starter alone, the start converter regulating speed), 15,150 rpm from light-off at
5 s, then 35,100 / 43,800 / 50,500 rpm at 13 / 20 / 26 s (ECU type file). After
light-off the speed governor meters the fuel and the start converter supplies a
fixed fraction of the nominal drag torque; the starter is cut at 55 % speed (60 s
at the latest). "Available" = 95 % speed held for 3 s; load and bleed are applied
only then.

Speed governor (PI on the speed error e = N_ref - N in rpm; the fuel-to-speed gain
of this spool is nearly the same at all speeds, so the gains are fixed):

    W_cmd = clip(Kp * e + I,  W_min * d,  W_acc(n) * d * trim),   I' = Ki * e (clamped: no windup)

with d = delta / sqrt(theta) (corrected-flow schedules), W_acc the acceleration
schedule (start fuel limit) and `trim` the hung-start enrichment: while the start
is stalled (governor on the limit, dn/dt below the stall rate, speed below 90 %)
trim rises at hung_trim_rate_per_s up to hung_trim_max.

What an APU type may change by its [ecu] table (sim.schedules; the defaults are apu131's): the start
set point (start_schedule: the staircase or a continuous ramp), light-off on a speed as well as a time
(light_off_speed: fuel and ignition at light_off_s or later, once the speed is reached), the shape of
the acceleration limit (accel_limit_form), in the start an EGT limiter min-selected with the
governor (W_cmd = max(W_min * d, min(W_gov, W_egt)), sim.schedules.EgtLimiter), in running bleed
shedding on EGT (sim.schedules.BleedShedder: the bleed applied, and sent as BleedDemand, is the demand
times a share the EGT limit sets), and an EGT over-temperature auto-shutdown (egt_trip_k) beside the
overspeed one.
"""

from __future__ import annotations

from dataclasses import dataclass

from sim.profiles import MODE_INDEX, Profile
from sim.schedules import BleedShedder, EgtLimiter, accel_limit, start_schedule

OFF, START, ACCEL, RUN, LOAD, COOLDOWN, SHUTDOWN = (MODE_INDEX[m] for m in (
    "OFF", "START", "ACCEL", "RUN", "LOAD", "COOLDOWN", "SHUTDOWN"))


@dataclass(slots=True)
class ControlOutput:
    mode: int = START
    speed_setpoint_rpm: float = 0.0
    fuel_cmd_kgh: float = 0.0
    starter_on: bool = True
    starter_cmd_nm: float = 0.0
    generator_kw: float = 0.0
    bleed_pct: float = 0.0


class EngineControl:
    """The ECU's sequencer and governor. `tick(t, n_meas)` -> ControlOutput (no I/O)."""

    def __init__(self, apu_type: dict, profile: Profile, nominal_drag) -> None:
        e = apu_type["ecu"]
        st = apu_type["starter"]
        self.rated = float(apu_type["spool"]["rated_speed_rpm"])
        self.schedule = start_schedule(e)
        self.light_off_s = float(e["light_off_s"])
        self.light_off_speed = float(e.get("light_off_speed", 0.0))
        self.light_off_fuel = float(e["light_off_fuel_kgh"])
        self.cut_speed = float(e["starter_cutout_speed"])
        self.cut_time = float(e["starter_cutout_time_s"])
        self.avail_speed = float(e["available_speed"])
        self.avail_delay = float(e["available_delay_s"])
        self.overspeed = float(e["overspeed_trip"])
        self.egt_trip = float(e.get("egt_trip_k", "inf"))
        self.egt_limiter = EgtLimiter.from_type(e)      # the start's EGT limit (fuel)
        self.bleed_shedder = BleedShedder.from_type(e)  # the running EGT limit (bleed)
        self.kp = float(e["governor_kp_kgh_per_rpm"])
        self.ki = float(e["governor_ki_kgh_per_rpm_s"])
        self.min_fuel = float(e["min_fuel_kgh"])
        self.trim_rate = float(e["hung_trim_rate_per_s"])
        self.trim_max = float(e["hung_trim_max"])
        self.stall_rate = float(e["stall_rate_per_s"])
        self.ref_rate = float(e["setpoint_rate_rpm_s"])
        self.assist = float(st["assist_fraction"])
        self.crank_kp = float(st["crank_speed_gain_nm"])
        self.crank_ki = float(st["crank_speed_integral_nm_s"])
        self.st_tmax = float(st["max_torque_nm"])
        self.st_pmax = float(st["max_power_kw"]) * 1e3
        self.omega100 = self.rated * 2.0 * 3.141592653589793 / 60.0
        self.profile = profile
        self.nominal_drag = nominal_drag     # callable n -> N m (the ECU's drag schedule for this ambient)
        theta = profile.inlet_temp_k / 288.15
        delta = profile.ambient_pressure_kpa / 101.325
        self.dens = delta / theta ** 0.5
        self.accel_limit = accel_limit(e, theta, delta)   # n -> the acceleration fuel limit here, kg/h
        self.out = ControlOutput()
        self.ref = 0.0   # the reference ramps up from standstill at the rate limit
        self.integ = 0.0
        self.crank_integ = 0.0
        self.trim = 1.0
        self.lit = False
        self.starter_on = True
        self.available_at: float | None = None   # time the APU became available
        self.above_since: float | None = None
        self.tripped = False
        self.n_prev = 0.0
        self.ndot = 0.0
        self.t_prev: float | None = None
        self.start_complete_s: float | None = None   # time of reaching 95 % speed
        self.egt_limited = False   # the EGT limiter had the fuel on the last tick

    def tick(self, t: float, n: float, egt_k: float | None = None) -> ControlOutput:
        """One 10-ms task: n the speed pickup (fraction of 100 %), egt_k the EGT reading (K; for the
        EGT limiter and trip, ignored by a type without them)."""
        # Runs every 10 ms: state read once into locals and written back once, min/max of two floats as
        # conditional expressions giving the same value (min(1.0, x) is x if x < 1.0 else 1.0, and so on)
        t_prev = self.t_prev
        dt = 0.01 if t_prev is None else t - t_prev
        self.t_prev = t
        if dt > 0:
            r = dt / 0.2
            self.ndot += (((n - self.n_prev) / dt) - self.ndot) * (r if r < 1.0 else 1.0)
        self.n_prev = n
        o = self.out
        p = self.profile
        rated = self.rated
        rpm = n * rated
        available_at = self.available_at
        starter_on = self.starter_on
        if n >= self.avail_speed and self.start_complete_s is None:
            self.start_complete_s = t
        if n > self.overspeed or (egt_k is not None and egt_k > self.egt_trip):
            self.tripped = True
        shutdown = self.tripped or (p.shutdown_at_s is not None and t >= p.shutdown_at_s)
        # ---- set point and mode
        if shutdown:
            sp = 0.0
            mode = SHUTDOWN if n > 0.05 else OFF
            starter_on = self.starter_on = False
        elif available_at is None:
            sp = self.schedule(t)
            if starter_on and (n >= self.cut_speed or t >= self.cut_time):
                starter_on = self.starter_on = False
            mode = START if starter_on else ACCEL
            if n >= self.avail_speed:
                if self.above_since is None:
                    self.above_since = t
                if t - self.above_since >= self.avail_delay:
                    available_at = self.available_at = t
            else:
                self.above_since = None
        else:
            sp = self.schedule.final
            mode = RUN
        gen_kw, bleed = 0.0, 0.0
        if available_at is not None and not shutdown:
            if p.cooldown_at_s is not None and t >= p.cooldown_at_s:
                mode = COOLDOWN
            else:
                gen_kw, bleed = p.demand(t)
                mode = LOAD if (gen_kw > 0.0 or bleed > 0.0) else RUN
                if self.bleed_shedder is not None and egt_k is not None:
                    bleed = self.bleed_shedder.apply(bleed, egt_k, dt)
        # ---- reference (rate limited)
        ref = self.ref
        step = self.ref_rate * dt
        if sp > ref + step:
            ref += step
        elif sp < ref - step:
            ref -= step
        else:
            ref = sp
        self.ref = ref
        # ---- starter
        starter_nm = 0.0
        lit = self.lit
        if starter_on and not shutdown:
            if not lit:
                # start converter in speed mode, clamped to its (nominal) torque-speed limit
                e_n = (ref - rpm) / rated
                u_max = min(self.st_tmax, self.st_pmax / (self.omega100 * max(n, 0.05)))
                u = self.crank_kp * e_n + self.crank_integ
                if 0.0 < u < u_max or (u <= 0.0 < e_n) or (u >= u_max and e_n < 0.0):
                    self.crank_integ += self.crank_ki * e_n * dt
                starter_nm = min(max(0.0, u), u_max)
            else:
                starter_nm = self.assist * self.nominal_drag(n)
        # ---- fuel
        fuel = 0.0
        if not shutdown:
            dens = self.dens
            if not lit and t >= self.light_off_s and n >= self.light_off_speed:
                lit = self.lit = True
                self.integ = self.light_off_fuel * dens
            if lit:
                kp, ki, integ = self.kp, self.ki, self.integ
                e_rpm = ref - rpm
                lo = self.min_fuel * dens
                hi = self.accel_limit(n) * self.trim
                u = kp * e_rpm + integ
                if u > hi:
                    fuel = hi
                    if e_rpm < 0:
                        integ += ki * e_rpm * dt
                    else:
                        integ = hi - kp * e_rpm
                    # hung-start logic: enrich the start fuel limit while the start is stalled
                    if available_at is None and n < 0.9 and self.ndot < self.stall_rate:
                        self.trim = min(self.trim_max, self.trim + self.trim_rate * dt)
                elif u < lo:
                    fuel = lo
                    if e_rpm > 0:
                        integ += ki * e_rpm * dt
                    else:
                        integ = lo - kp * e_rpm
                else:
                    fuel = u
                    integ += ki * e_rpm * dt
                if self.egt_limiter is not None and egt_k is not None and available_at is None:
                    fuel, integ = self._limit_egt(fuel, integ, lo, e_rpm, egt_k, dt)
                self.integ = integ
        else:
            self.lit = False
        o.mode = mode
        o.speed_setpoint_rpm = sp
        o.fuel_cmd_kgh = fuel
        o.starter_on = starter_on and not shutdown
        o.starter_cmd_nm = starter_nm
        o.generator_kw = gen_kw
        o.bleed_pct = bleed
        return o

    def _limit_egt(self, fuel: float, integ: float, lo: float, e_rpm: float, egt_k: float,
                   dt: float) -> tuple[float, float]:
        """min-select of the governor's fuel and the EGT limiter's (never below the lean limit lo); while the
        limiter has the fuel the governor's integrator is back-calculated to it (no windup)."""
        w_egt = self.egt_limiter.demand(self.out.fuel_cmd_kgh, egt_k, dt)
        self.egt_limited = w_egt < fuel
        if self.egt_limited:
            fuel = w_egt if w_egt > lo else lo
            integ = fuel - self.kp * e_rpm
        return fuel, integ
