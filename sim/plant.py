"""The APU "truth" plant: a nonlinear single-shaft gas turbine, integrated at a fixed step.

State: spool speed n (fraction of 100 %), fuel metering valve output, EGT, oil
pressure, oil temperature, vibration, and the ECU's sensor lags (the ECU reads
lagged values; the truth is the physical state).

Spool (torque balance, omega = omega_100 * n):

    J * omega_100 * dn/dt = T_turbine + T_starter - T_compressor - T_bleed - T_generator - T_friction

    T_turbine    = eta * w * n_e^(x-1) * eta_c(n) * (1 - m_hung * s_h * g(n)) * W_f * LHV / omega_100
                   (shaft work fraction w * n^x of the fuel heat; n_e = max(n, 0.05))
    eta_c(n)     = 1 - c0 * exp(-n / c1)                   combustion efficiency
    T_compressor = (T_c100 * n^2 + B * exp(-((n - n_B)/w_B)^2)) * delta / sqrt(theta)
                   (delta = p/101.325, theta = T_in/288.15; B: the low-efficiency region the start
                    must cross, where a weak starter hangs)
    T_bleed      = T_b100 * (bleed/100) * n^2 * delta / sqrt(theta)
    T_generator  = P_gen / (eta_gen * omega)
    T_friction   = T_coulomb * tanh(n / 0.005) + T_viscous * n
    T_starter    = min(T_cmd, T_max, P_max / omega) * (1 - m_hung)
    (hung_start: m_hung of the starter torque and s_h * m_hung of the light-off torque lost,
     g(n) = exp(-((n - n_B) / (1.5 w_B))^2), i.e. where the start has least margin)

Fuel: W_f = valve * (1 + metering_error), valve' = (W_cmd - valve) / tau_valve.

EGT (first-order lag tau_egt towards)

    EGT_ss = T_in + b * n^2 * theta + a * far + excess_egt * W_f / W_f,full
    far    = W_f / m_air,  m_air = m_100 * n * delta / theta

Oil pressure (lag tau_p towards) p_ss = min(p_pump, p_reg) - drop * n^2,
    p_pump = (p0 * (1 - exp(-n/0.05)) + k * n^2) * (1 - c_v (T_oil - 60))
    (p_reg: the type's pressure regulator, [oil] regulated_pressure_kpa; none: p_ss = p_pump - drop * n^2).
Oil temperature (lag tau_T towards) T_in - 273.15 + (offset * min(1, n/0.1) + r_n * n + r_l * P_gen) + rise.
Vibration (RMS detector lag towards) (v_0 + excess) * n^2 + u * n^2 * A(n / n_c), A = resonance amplification.

Optional subsystems, switched on by the type file (sim.subsystems; apu131 has none): a load compressor
with inlet guide vanes ([load_compressor]: T_bleed = T_b100 * igv^e * n^2 * delta / sqrt(theta), the
vanes slewing towards their schedule on bleed demand and inlet temperature) and the oil pressure
regulator above. Type-specific unit-to-unit spread: [unit_spread] extra = ["section.key", ...], drawn
after UNIT_SPREAD's.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gateway.errors import UsageError
from sim.subsystems import IgvLoadCompressor, regulated_oil_pressure

TYPES_DIR = Path(__file__).resolve().parent / "types"
ISA_T_K = 288.15
ISA_P_KPA = 101.325
# Parameters that vary from unit to unit (scaled by 1 + mismatch * N(0, 1), clipped to +-2.5 sigma).
UNIT_SPREAD: tuple[tuple[str, str], ...] = (
    ("spool", "inertia_kgm2"), ("spool", "friction_coulomb_nm"), ("spool", "friction_viscous_nm"),
    ("compressor", "drag_torque_100_nm"), ("compressor", "bleed_torque_100_nm"), ("compressor", "air_flow_100_kgs"),
    ("turbine", "shaft_work_fraction"), ("turbine", "fuel_valve_lag_s"),
    ("starter", "max_torque_nm"), ("starter", "max_power_kw"),
    ("egt", "lag_s"), ("egt", "far_gain_k"), ("egt", "compression_rise_k"),
    ("oil", "pressure_base_kpa"), ("oil", "pressure_gain_kpa"), ("oil", "pressure_lag_s"),
    ("oil", "temp_rise_speed_degc"),
    ("vibration", "base_100_mm_s"), ("vibration", "imbalance_100_mm_s"), ("vibration", "critical_speed"),
)


def known_types() -> list[str]:
    """The APU types shipped in sim/types/ (their names)."""
    return sorted(f.stem for f in TYPES_DIR.glob("*.toml"))


def load_apu_type(name_or_path: str | Path = "apu131") -> dict[str, Any]:
    """The parameters of one APU type (sim/types/NAME.toml, or a path to such a file)."""
    p = Path(name_or_path)
    if p.suffix != ".toml":
        p = TYPES_DIR / f"{name_or_path}.toml"
    if not p.is_file():
        known = ", ".join(known_types())
        raise UsageError(f"APU type {name_or_path!r}: no file {p} (known types: {known})")
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"{p}: not valid TOML: {exc}") from exc


def draw_unit(apu_type: dict[str, Any], mismatch: float, rng: np.random.Generator) -> dict[str, Any]:
    """One unit of the type: every UNIT_SPREAD parameter scaled by 1 + mismatch * z, z ~ N(0,1) clipped to +-2.5;
    then the type's own [unit_spread] extra parameters ("section.key") the same way, drawn after them."""
    unit = {k: dict(v) if isinstance(v, dict) else v for k, v in apu_type.items()}
    z = np.clip(rng.standard_normal(len(UNIT_SPREAD)), -2.5, 2.5)
    for (sec, key), zi in zip(UNIT_SPREAD, z):
        unit[sec][key] = float(apu_type[sec][key]) * (1.0 + mismatch * float(zi))
    extra = [tuple(name.split(".", 1)) for name in apu_type.get("unit_spread", {}).get("extra", [])]
    if extra:
        z = np.clip(rng.standard_normal(len(extra)), -2.5, 2.5)
        for (sec, key), zi in zip(extra, z):
            unit[sec][key] = float(apu_type[sec][key]) * (1.0 + mismatch * float(zi))
    return unit


@dataclass(slots=True)
class FaultEffects:
    """What the active fault does to the plant at this instant (neutral values = healthy)."""

    turbine_efficiency: float = 1.0   # multiplier on the turbine's shaft work (egt_overtemp < 1)
    egt_excess_k: float = 0.0         # EGT excess at full-power fuel flow, K (scaled by W_f / W_f,full)
    metering_error: float = 0.0       # delivered fuel = valve * (1 + metering_error)
    starter_loss: float = 0.0         # hung_start: fraction of starter and light-off torque lost
    oil_drop_kpa: float = 0.0         # oil pressure deficit at 100 % speed (~ n^2), kPa
    oil_temp_rise_degc: float = 0.0   # extra oil temperature, degC
    vibration_excess_mm_s: float = 0.0  # vibration excess at 100 % speed (~ n^2), mm/s


HEALTHY = FaultEffects()


@dataclass(slots=True)
class PlantState:
    n: float = 0.0            # spool speed, fraction of 100 %
    valve: float = 0.0        # metering valve output, kg/h
    fuel_flow: float = 0.0    # delivered fuel, kg/h
    egt: float = ISA_T_K      # K
    oil_pressure: float = 0.0  # kPa
    oil_temp: float = 15.0    # degC
    vibration: float = 0.0    # mm/s
    starter_torque: float = 0.0  # delivered starter torque, N m
    igv: float = 0.0          # load compressor inlet guide vanes, fraction of full open (types with IGVs)
    # ECU sensor front ends (lagged readings before noise)
    s_speed: float = 0.0
    s_egt: float = ISA_T_K
    s_oil_pressure: float = 0.0
    s_fuel_flow: float = 0.0
    s_oil_temp: float = 15.0


@dataclass
class ApuPlant:
    """The plant of one unit (parameters already drawn) in one ambient. `step` advances it by dt."""

    unit: dict[str, Any]
    inlet_temp_k: float = ISA_T_K
    ambient_pressure_kpa: float = ISA_P_KPA
    state: PlantState = field(default_factory=PlantState)

    def __post_init__(self) -> None:
        u = self.unit
        sp, co, tu, st, eg, oi, vi, se = (u["spool"], u["compressor"], u["turbine"], u["starter"], u["egt"],
                                          u["oil"], u["vibration"], u["sensors"])
        self.rated_rpm = float(sp["rated_speed_rpm"])
        self.omega100 = self.rated_rpm * 2.0 * math.pi / 60.0
        self.j_omega = float(sp["inertia_kgm2"]) * self.omega100
        self.t_coul = float(sp["friction_coulomb_nm"])
        self.t_visc = float(sp["friction_viscous_nm"])
        self.eta_gen = float(sp["generator_efficiency"])
        self.tc100 = float(co["drag_torque_100_nm"])
        self.tb100 = float(co["bleed_torque_100_nm"])
        self.m100 = float(co["air_flow_100_kgs"])
        self.bump = float(co["start_drag_bump_nm"])
        self.bump_n = float(co["start_drag_bump_speed"])
        self.bump_w = float(co["start_drag_bump_width"])
        self.lhv = float(tu["fuel_lhv_mj_kg"]) * 1e6
        self.work = float(tu["shaft_work_fraction"])
        self.work_exp = float(tu["work_fraction_exponent"])
        self.comb_c0 = float(tu["combustion_loss_low_speed"])
        self.comb_c1 = float(tu["combustion_loss_speed"])
        self.tau_valve = float(tu["fuel_valve_lag_s"])
        reg = oi.get("regulated_pressure_kpa")
        self.oil_reg = None if reg is None else float(reg)   # pressure regulator (None: pump pressure only)
        self.hung_turbine = float(tu.get("hung_start_turbine_share", 0.5))
        self.st_tmax = float(st["max_torque_nm"])
        self.st_pmax = float(st["max_power_kw"]) * 1e3
        self.tau_egt = float(eg["lag_s"])
        self.egt_a = float(eg["far_gain_k"])
        self.egt_b = float(eg["compression_rise_k"])
        self.oil_p0 = float(oi["pressure_base_kpa"])
        self.oil_k = float(oi["pressure_gain_kpa"])
        self.oil_visc = float(oi["viscosity_coeff_per_degc"])
        self.tau_oil_p = float(oi["pressure_lag_s"])
        self.tau_oil_t = float(oi["temp_lag_s"])
        self.oil_rn = float(oi["temp_rise_speed_degc"])
        self.oil_rl = float(oi["temp_rise_load_degc_per_kw"])
        self.oil_off = float(oi["temp_rise_offset_degc"])
        self.vib0 = float(vi["base_100_mm_s"])
        self.vib_u = float(vi["imbalance_100_mm_s"])
        self.vib_nc = float(vi["critical_speed"])
        self.vib_zeta = float(vi["damping_ratio"])
        self.tau_vib = float(vi["lag_s"])
        self.tau_s = {k: float(se[f"{k}_lag_s"]) for k in ("rotor_speed", "egt", "oil_pressure", "fuel_flow",
                                                           "oil_temp")}
        self.theta = self.inlet_temp_k / ISA_T_K
        self.delta = self.ambient_pressure_kpa / ISA_P_KPA
        self.density = self.delta / math.sqrt(self.theta)   # drag and schedule correction delta/sqrt(theta)
        self.wf_full = self.full_power_fuel_kgh()
        self.igv = IgvLoadCompressor.from_type(u, self.inlet_temp_k)   # None: bleed torque ~ bleed demand
        s = self.state
        if self.igv is not None:
            s.igv = self.igv.igv_min
        s.egt = s.s_egt = self.inlet_temp_k
        s.oil_temp = s.s_oil_temp = self.inlet_temp_k - 273.15
        self._alpha_cache: dict[float, tuple[float, ...]] = {}
        self.advance = self._make_advance()   # see _make_advance

    # ----------------------------------------------------------------- references
    def full_power_fuel_kgh(self, generator_kw: float | None = None, bleed_pct: float = 100.0) -> float:
        """Steady fuel flow at 100 % speed with rated generator load and full bleed, ISA sea level, kg/h."""
        if generator_kw is None:
            generator_kw = float(self.unit["spool"].get("rated_generator_kw", 90.0))
        torque = (self.tc100 + self.tb100 * bleed_pct / 100.0 + self.t_coul + self.t_visc
                  + generator_kw * 1e3 / (self.eta_gen * self.omega100))
        eta_c = 1.0 - self.comb_c0 * math.exp(-1.0 / self.comb_c1)
        per_kgs = self.work * eta_c * self.lhv / self.omega100
        return torque / per_kgs * 3600.0

    def full_power_far(self) -> float:
        """Fuel-air ratio at full power, ISA (used to split the egt_overtemp excess)."""
        return self.wf_full / 3600.0 / self.m100

    def nominal_drag_nm(self, n: float) -> float:
        """Smooth compressor and friction torque at speed n in this plant's ambient (no start bump)."""
        return self.tc100 * n * n * self.density + self.t_coul + self.t_visc * n

    # ----------------------------------------------------------------- dynamics
    def _alphas(self, dt: float) -> tuple[float, ...]:
        a = self._alpha_cache.get(dt)
        if a is None:
            f = lambda tau: 1.0 - math.exp(-dt / tau) if tau > 0 else 1.0  # noqa: E731 (exact first-order step)
            ts = self.tau_s
            a = (f(self.tau_valve), f(self.tau_egt), f(self.tau_oil_p), f(self.tau_oil_t), f(self.tau_vib),
                 f(ts["rotor_speed"]), f(ts["egt"]), f(ts["oil_pressure"]), f(ts["fuel_flow"]), f(ts["oil_temp"]))
            self._alpha_cache[dt] = a
        return a

    def _make_advance(self):
        """`advance(steps, dt, fuel_cmd_kgh, starter_cmd_nm, generator_kw, bleed_pct, fx=HEALTHY)`: `steps`
        steps of dt (s) with the ECU's commands and the fault effects held; returns the (mutated) state.
        Built once per plant (self.advance) as a closure over the plant's parameters (fixed once it is built).

        The same arithmetic as `steps` calls of one step, operation for operation (same rounding), but with
        the parameters bound once (closure variables), and the fault effects and the state in local variables
        for the whole call (the scenario runs the plant's sub-steps of one ECU tick through one call:
        attribute look-ups were most of the cost). Only terms that are constant over the call are hoisted,
        and only where they were already evaluated first (a left operand of the expression they are in),
        so no rounding changes.
        """
        alpha_cache = self._alpha_cache
        alphas = self._alphas
        exp, tanh, sqrt = math.exp, math.tanh, math.sqrt
        dens, theta, delta = self.density, self.theta, self.delta
        bump_n, bump_w, bump = self.bump_n, self.bump_w, self.bump
        comb_c0, comb_c1 = self.comb_c0, self.comb_c1
        lhv, omega100, j_omega = self.lhv, self.omega100, self.j_omega
        st_pmax, st_tmax = self.st_pmax, self.st_tmax
        t_coul, t_visc, m100 = self.t_coul, self.t_visc, self.m100
        inlet, egt_a, egt_b, wf_full = self.inlet_temp_k, self.egt_a, self.egt_b, self.wf_full
        oil_off, oil_rn, oil_p0, oil_k, oil_visc = self.oil_off, self.oil_rn, self.oil_p0, self.oil_k, self.oil_visc
        vib_nc, vib_u, vib0 = self.vib_nc, self.vib_u, self.vib0
        tc100, tb100, eta_gen, oil_rl, work = self.tc100, self.tb100, self.eta_gen, self.oil_rl, self.work
        hung_turbine = self.hung_turbine
        oil_reg, igv = self.oil_reg, self.igv
        # constant (each was the first-evaluated sub-expression of its term)
        work_pow = self.work_exp - 1.0
        bump_wh = 1.5 * bump_w
        zeta2 = 2.0 * self.vib_zeta
        inlet_c = inlet - 273.15

        def advance(steps: int, dt: float, fuel_cmd_kgh: float, starter_cmd_nm: float, generator_kw: float,
                    bleed_pct: float, fx: FaultEffects = HEALTHY) -> PlantState:
            s = self.state
            a = alpha_cache.get(dt)
            a_valve, a_egt, a_op, a_ot, a_vib, a_sn, a_se, a_sp, a_sf, a_st = a if a is not None else alphas(dt)
            # constant over the call (each was the first-evaluated sub-expression of its term)
            meter = 1.0 + fx.metering_error
            m_hung = fx.starter_loss
            st_keep = 1.0 - m_hung
            eff_work = fx.turbine_efficiency * work
            if igv is None:
                drag_coef = tc100 + tb100 * bleed_pct * 0.01
            else:   # the vanes move once per call (an ECU tick), the torque follows them
                s.igv = igv.slew(s.igv, bleed_pct, steps * dt)
                drag_coef = tc100 + tb100 * igv.torque_fraction(s.igv)
            gen_w = generator_kw * 1e3
            oil_load = oil_rl * generator_kw
            egt_excess, oil_rise, oil_drop = fx.egt_excess_k, fx.oil_temp_rise_degc, fx.oil_drop_kpa
            vib_base = vib0 + fx.vibration_excess_mm_s
            n, valve, egt, oil_t, oil_p, vib = s.n, s.valve, s.egt, s.oil_temp, s.oil_pressure, s.vibration
            s_speed, s_egt, s_oil_p, s_fuel, s_oil_t = s.s_speed, s.s_egt, s.s_oil_pressure, s.s_fuel_flow, s.s_oil_temp
            wf, t_st = s.fuel_flow, s.starter_torque
            for _ in range(steps):
                ne = n if n > 0.05 else 0.05
                # fuel metering valve (actuator lag) and the metering fault
                valve = valve + a_valve * (fuel_cmd_kgh - valve)
                if valve < 0.0:
                    valve = 0.0
                wf = valve * meter
                wf_kgs = wf / 3600.0
                # torques
                g_hung = 0.0
                if m_hung:  # light-off torque lost where the start has least margin (around the drag bump)
                    xh = (n - bump_n) / bump_wh
                    g_hung = hung_turbine * exp(-xh * xh)
                eta_c = 1.0 - comb_c0 * exp(-n / comb_c1)
                t_turb = (eff_work * ne ** work_pow * eta_c
                          * (1.0 - m_hung * g_hung) * wf_kgs * lhv / omega100)
                omega = omega100 * ne
                t_st = starter_cmd_nm
                if t_st > 0.0:
                    lim = st_pmax / omega
                    if lim > st_tmax:
                        lim = st_tmax
                    if t_st > lim:
                        t_st = lim
                    t_st *= st_keep
                else:
                    t_st = 0.0
                n2 = n * n
                x = (n - bump_n) / bump_w
                xx = x * x                 # -x * x is -(x * x) bit for bit (rounding is sign-symmetric)
                t_drag = (drag_coef * n2 + (bump * exp(-xx) if xx < 16.0 else 0.0)) * dens
                t_gen = gen_w / (eta_gen * omega) if generator_kw > 0.0 else 0.0
                t_fric = t_coul * tanh(n / 0.005) + t_visc * n
                n_new = n + dt * (t_turb + t_st - t_drag - t_gen - t_fric) / j_omega
                if n_new < 0.0:
                    n_new = 0.0
                # EGT
                m_air = m100 * ne * delta / theta
                egt_ss = (inlet + egt_b * n2 * theta + egt_a * wf_kgs / m_air
                          + egt_excess * wf / wf_full)
                egt = egt + a_egt * (egt_ss - egt)
                # oil
                oil_t_ss = (inlet_c + oil_off * (n * 10.0 if n < 0.1 else 1.0)
                            + oil_rn * n + oil_load + oil_rise)
                oil_t = oil_t + a_ot * (oil_t_ss - oil_t)
                p_ss = (oil_p0 * (1.0 - exp(-n / 0.05)) + oil_k * n2) * (1.0 - oil_visc * (oil_t - 60.0))
                if oil_reg is not None:
                    p_ss = regulated_oil_pressure(p_ss, oil_reg)
                p_ss = p_ss - oil_drop * n2
                if p_ss < 0.0:
                    p_ss = 0.0
                oil_p = oil_p + a_op * (p_ss - oil_p)
                # vibration: balanced-rotor term + imbalance through the first critical speed + fault
                r = n / vib_nc
                amp = 1.0 / sqrt((1.0 - r * r) ** 2 + (zeta2 * r) ** 2)
                vib_ss = vib_base * n2 + vib_u * n2 * amp
                vib = vib + a_vib * (vib_ss - vib)
                n = n_new
                # the ECU's sensor front ends
                s_speed += a_sn * (n - s_speed)
                s_egt += a_se * (egt - s_egt)
                s_oil_p += a_sp * (oil_p - s_oil_p)
                s_fuel += a_sf * (wf - s_fuel)
                s_oil_t += a_st * (oil_t - s_oil_t)
            s.n, s.valve, s.fuel_flow, s.egt, s.oil_temp, s.oil_pressure, s.vibration = (
                n, valve, wf, egt, oil_t, oil_p, vib)
            s.starter_torque = t_st
            s.s_speed, s.s_egt, s.s_oil_pressure, s.s_fuel_flow, s.s_oil_temp = s_speed, s_egt, s_oil_p, s_fuel, s_oil_t
            return s

        return advance
