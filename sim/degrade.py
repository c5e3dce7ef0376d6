"""Degradation runs: N consecutive cycles of one unit whose health parameter worsens every cycle.

    d = Degradation(mode="turbine", rate=2.0, cycles=60, seed=3)
    plan = degradation_plan(d)      # plan.cycles: [(Scenario, extra labels)], plan.limit_magnitude, ...
    for sc, extra in plan.cycles: ScenarioRun(sc) ... labels.update(extra)

Mode -> the simulator's fault mechanism (sim.faults), active from the start of every cycle (onset 0,
no ramp), its magnitude growing per cycle with scatter::

    turbine   egt_overtemp       M in K of EGT excess at full power
    oil_pump  oil_pressure_drop  M in kPa below the pump schedule at 100 % speed
    bearing   high_vibration     M in mm/s above the vibration schedule at 100 % speed

    M_i = max(0, initial + rate * i + scatter * rate * z_i),  z_i ~ N(0, 1),  i = 0 .. N-1

One unit (drawn once from `seed` with the given mismatch, written out as an APU type file, so every
cycle runs that same unit with mismatch 0); each cycle has its own seed for profile (ambient, load and
bleed steps) and sensor noise. Cycle i's timestamps start at i * cycle_spacing_s, so the cycles of a
unit are in time order.

The truth: the trended parameter at the reference point (ISA, 100 % speed, reference generator load
and bleed, the plant's noise-free truth) as a function of M is found by running the plant there at
three magnitudes (it is close to linear; a quadratic through the three is solved); the limit magnitude
M_L is where it meets the limit, and the true cycles to limit at cycle i is (M_L - initial) / rate - i
(the mean degradation path; the scatter is what a forecast must see through). The limits and the
reference point default to the gateway's defaults (gateway/data/trend.toml; a test holds them equal;
sim/ does not read the gateway's configuration).
"""

from __future__ import annotations

import hashlib
import math
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from gateway.errors import UsageError
from sim.plant import draw_unit, load_apu_type
from sim.profiles import Profile, draw_profile, profile_limits
from sim.scenario import Scenario, ScenarioRun

MODES: dict[str, str] = {"turbine": "egt_overtemp", "oil_pump": "oil_pressure_drop", "bearing": "high_vibration"}
# mode -> (trended quantity in /sim/truth, direction of the limit, the gateway's trend record key)
TRUTH_PARAMETER: dict[str, tuple[str, str, str]] = {
    "turbine": ("egt", "max", "egt_margin_k"),
    "oil_pump": ("oil_pressure", "min", "oil_pressure_ref_kpa"),
    "bearing": ("vibration", "max", "vibration_100_mm_s"),
}
# Mirrors of gateway/data/trend.toml's defaults (tests/test_trend_sim.py holds them equal).
DEFAULT_LIMITS: dict[str, float] = {"turbine": 948.15, "oil_pump": 250.0, "bearing": 5.0}
REFERENCE_LOAD_KW = 45.0
REFERENCE_BLEED_PCT = 0.0


@dataclass(frozen=True)
class Degradation:
    mode: str
    rate: float                      # magnitude added per cycle (fault unit)
    cycles: int
    seed: int = 0
    duration_s: float = 70.0
    scatter: float = 1.0             # sd of the per-cycle magnitude, in cycles' worth of degradation
    initial: float = 0.0             # magnitude at cycle 0
    mismatch: float = 0.03
    noise_scale: float = 1.0
    apu_type: str = "apu131"
    limit: float | None = None       # None: DEFAULT_LIMITS[mode]
    reference_load_kw: float = REFERENCE_LOAD_KW
    reference_bleed_pct: float = REFERENCE_BLEED_PCT
    cycle_spacing_s: float = 3600.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise UsageError(f"--degrade {self.mode!r}: use one of {', '.join(MODES)}")
        if not (math.isfinite(self.rate) and self.rate >= 0):
            raise UsageError(f"--rate {self.rate}: must be a finite number >= 0 (fault units per cycle)")
        if not (1 <= int(self.cycles) <= 100000):
            raise UsageError(f"--cycles {self.cycles}: must be 1..100000")
        if not (0.0 <= self.scatter <= 100.0):
            raise UsageError(f"scatter {self.scatter}: must be 0..100")
        if self.cycle_spacing_s < self.duration_s:
            raise UsageError("cycle_spacing_s must be at least the cycle duration")


@dataclass
class DegradationPlan:
    degradation: Degradation
    unit_type_path: Path
    limit: float
    limit_magnitude: float                  # M at which the trended parameter reaches the limit
    life_cycles: float                      # (M_L - initial) / rate: cycle index at the limit
    reference_truth: list[tuple[float, float]] = field(default_factory=list)   # (M, truth value)
    cycles: list[tuple[Scenario, dict]] = field(default_factory=list)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def unit_type_file(apu_type: str, mismatch: float, seed: int) -> Path:
    """The unit drawn from `seed` written as an APU type file (content-addressed in the temp dir)."""
    base = load_apu_type(apu_type)
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), 0x0D15EA5E])))
    unit = draw_unit(base, mismatch, rng)
    lines = [f"# unit drawn from APU type {apu_type!r}, mismatch {mismatch}, unit seed {seed} (sim.degrade)"]
    for k, v in unit.items():
        if not isinstance(v, dict):
            lines.append(f"{k} = {_toml_value(v)}")
    for sec, tab in unit.items():
        if isinstance(tab, dict):
            lines.append(f"\n[{sec}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in tab.items())
    text = "\n".join(lines) + "\n"
    d = Path(tempfile.gettempdir()) / "apugw-units"
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"unit-{hashlib.sha256(text.encode()).hexdigest()[:16]}.toml"
    if not path.exists():
        tmp = path.with_suffix(f".tmp{np.random.default_rng().integers(1 << 30)}")
        tmp.write_text(text)
        tmp.replace(path)
    return path


def reference_truth(d: Degradation, unit_path: Path, magnitude: float, duration_s: float = 60.0) -> float:
    """The plant's noise-free truth of the mode's quantity at the reference point with magnitude M."""
    quantity = TRUTH_PARAMETER[d.mode][0]
    bleed = [(38.0, d.reference_bleed_pct)] if d.reference_bleed_pct > 0 else []
    prof = Profile(duration_s=duration_s, inlet_temp_k=288.15, ambient_pressure_kpa=101.325,
                   generator_steps=[(38.0, d.reference_load_kw)] if d.reference_load_kw > 0 else [],
                   bleed_steps=bleed)
    sc = Scenario(duration_s=duration_s, seed=1, fault=MODES[d.mode] if magnitude > 0 else None,
                  onset_s=0.0 if magnitude > 0 else None, ramp_s=0.0 if magnitude > 0 else None,
                  magnitude=magnitude if magnitude > 0 else None, mismatch=0.0, noise_scale=0.0,
                  apu_type=str(unit_path), profile=prof)
    vals = [obj[quantity] for kind, obj in ScenarioRun(sc) if kind == "truth" and obj["t"] >= duration_s - 5.0]
    return float(np.mean(vals))


def limit_magnitude(d: Degradation, unit_path: Path) -> tuple[float, list[tuple[float, float]]]:
    """M at which the reference truth meets the limit: quadratic through M = 0, M1, 2 M1."""
    limit = d.limit if d.limit is not None else DEFAULT_LIMITS[d.mode]
    v0 = reference_truth(d, unit_path, 0.0)
    guess = {"turbine": 100.0, "oil_pump": 60.0, "bearing": 2.0}[d.mode]
    pts = [(0.0, v0), (guess, reference_truth(d, unit_path, guess)), (2 * guess, reference_truth(d, unit_path, 2 * guess))]
    m = np.array([p[0] for p in pts])
    v = np.array([p[1] for p in pts])
    c2, c1, c0 = np.polyfit(m, v, 2)
    if (limit - v0) * c1 <= 0:
        raise UsageError(f"--degrade {d.mode}: the healthy unit is already past the limit {limit} (truth {v0:.4g})")
    roots = np.roots([c2, c1, c0 - limit])
    roots = [float(r.real) for r in roots if abs(r.imag) < 1e-9 and r.real > 0]
    if not roots:
        raise UsageError(f"--degrade {d.mode}: the limit {limit} is never reached")
    return min(roots), pts


def cycle_profile(rng: np.random.Generator, duration_s: float, limits: dict | None = None) -> Profile:
    """One cycle's demands: the ambient (and, for cycles of 90 s or more, cool-down and shutdown) as
    sim.profiles draws them within `limits` (the type's, sim.profiles.profile_limits), with one
    generator-load step (25-65 kW, at most the type's largest) and no or one bleed step (20-60 %)
    when the APU is available, so that a short cycle still has a stretch of steady running."""
    base = draw_profile(rng, duration_s, limits)
    top = 65.0 if limits is None else min(65.0, float(limits["generator_kw"][1]))
    load = round(float(rng.uniform(25.0, top)))
    bleed = round(float(rng.uniform(20.0, 60.0))) if rng.random() < 0.5 else 0.0
    return Profile(duration_s=duration_s, inlet_temp_k=base.inlet_temp_k, ambient_pressure_kpa=base.ambient_pressure_kpa,
                   generator_steps=[(38.0, float(load))], bleed_steps=[(38.0, bleed)] if bleed else [],
                   cooldown_at_s=base.cooldown_at_s, shutdown_at_s=base.shutdown_at_s)


def degradation_plan(d: Degradation) -> DegradationPlan:
    """The N scenarios of a degradation run and their labels (the true cycles to limit included)."""
    unit_path = unit_type_file(d.apu_type, d.mismatch, d.seed)
    m_lim, pts = limit_magnitude(d, unit_path)
    limit = d.limit if d.limit is not None else DEFAULT_LIMITS[d.mode]
    life = (m_lim - d.initial) / d.rate if d.rate > 0 else math.inf
    plan = DegradationPlan(d, unit_path, limit, m_lim, life, pts)
    ss = np.random.SeedSequence([int(d.seed), 0xDE6A])
    rng = np.random.Generator(np.random.PCG64(ss))
    z = rng.standard_normal(int(d.cycles))
    seeds = rng.integers(0, 2**31 - 1, size=int(d.cycles))
    quantity, direction, key = TRUTH_PARAMETER[d.mode]
    prof_rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(d.seed), 0x9F0F])))
    limits = profile_limits(load_apu_type(d.apu_type))
    for i in range(int(d.cycles)):
        mag = max(0.0, d.initial + d.rate * i + d.scatter * d.rate * float(z[i]))
        fault = MODES[d.mode] if mag > 0 else None
        sc = Scenario(duration_s=d.duration_s, seed=int(seeds[i]), fault=fault, onset_s=0.0 if fault else None,
                      ramp_s=0.0 if fault else None, magnitude=round(mag, 6) if fault else None, mismatch=0.0,
                      noise_scale=d.noise_scale, apu_type=str(unit_path), t0=i * d.cycle_spacing_s,
                      profile=cycle_profile(prof_rng, d.duration_s, limits))
        extra = {"degradation": {
            "mode": d.mode, "fault": MODES[d.mode], "rate": d.rate, "cycle": i, "cycles": int(d.cycles),
            "magnitude": mag, "mean_magnitude": d.initial + d.rate * i, "scatter": d.scatter,
            "limit": limit, "limit_quantity": quantity, "limit_direction": direction, "trend_parameter": key,
            "limit_magnitude": m_lim, "life_cycles": life, "true_cycles_to_limit": life - i,
            "unit_seed": int(d.seed), "unit_mismatch": d.mismatch,
            "reference_load_kw": d.reference_load_kw, "reference_bleed_pct": d.reference_bleed_pct}}
        plan.cycles.append((sc, extra))
    return plan


def healthy_plan(d: Degradation) -> list[Scenario]:
    """The same unit and cycles without degradation (rate 0): what a forecast must not call failing."""
    plan = degradation_plan(replace(d, rate=0.0, initial=0.0))
    return [sc for sc, _ in plan.cycles]
