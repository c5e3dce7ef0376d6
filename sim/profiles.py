"""Operating profiles: what the operator asks of the APU over one cycle.

One cycle: start (the paper's Figure 1 staircase, run by the ECU's start
sequence, see sim.control), run at 100 %, generator-load and bleed steps, steady
running, cool-down at no load, shutdown (fuel off, spool-down). A profile is the
operator's side only (ambient, load and bleed demands, when to cool down and shut
down); the ECU applies load and bleed only once the APU is "available"
(95 % speed + 3 s), so a slow start defers them.

Randomised per seed within these limits (PROFILE_LIMITS): inlet temperature
250-320 K, ambient pressure 70-103 kPa, 2-4 generator steps of 15-90 kW, 1-2
bleed steps of 20-100 %, the step times, the cool-down length. An APU type may set its own
limits in its type file's [profile] table (any PROFILE_LIMITS key; e.g. apu36: hot and cold days and
high airports, inlet 233-323 K, ambient pressure 61.6-104 kPa, i.e. sea level to ~4,000 m); the
draws are the same in number and order whatever the limits.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gateway.contract import MODES
from gateway.errors import UsageError

MODE_INDEX = {m: i for i, m in enumerate(MODES)}

PROFILE_LIMITS = {
    "inlet_temp_k": (250.0, 320.0),
    "ambient_pressure_kpa": (70.0, 103.0),
    "generator_kw": (15.0, 90.0),
    "generator_steps": (2, 4),
    "bleed_pct": (20.0, 100.0),
    "bleed_steps": (1, 2),
    "cooldown_s": (10.0, 20.0),
    "shutdown_before_end_s": (18.0, 25.0),
    "first_load_s": 38.0,      # no load demand before this time (the start takes ~33 s)
}
# Shorter cycles than this have no cool-down and shutdown (start, run and load steps only).
MIN_FULL_CYCLE_S = 90.0


@dataclass
class Profile:
    """The operator's demands over one cycle. Step lists are (time s, value), sorted, value held until the next."""

    duration_s: float = 150.0
    inlet_temp_k: float = 288.15
    ambient_pressure_kpa: float = 101.325
    generator_steps: list[tuple[float, float]] = field(default_factory=list)
    bleed_steps: list[tuple[float, float]] = field(default_factory=list)
    cooldown_at_s: float | None = None   # loads off, 100 % no load (mode COOLDOWN)
    shutdown_at_s: float | None = None   # fuel off (mode SHUTDOWN, then OFF)

    def __post_init__(self) -> None:
        self._gt = [t for t, _ in self.generator_steps]
        self._bt = [t for t, _ in self.bleed_steps]

    def demand(self, t: float) -> tuple[float, float]:
        """(generator load kW, bleed demand %) the operator asks for at time t."""
        if self.cooldown_at_s is not None and t >= self.cooldown_at_s:
            return 0.0, 0.0
        # the step in force at t of each (the last whose time is <= t; 0 before the first)
        i = bisect.bisect_right(self._gt, t) - 1
        j = bisect.bisect_right(self._bt, t) - 1
        return (self.generator_steps[i][1] if i >= 0 else 0.0), (self.bleed_steps[j][1] if j >= 0 else 0.0)

    def as_dict(self) -> dict:
        return {"inlet_temp_k": self.inlet_temp_k, "ambient_pressure_kpa": self.ambient_pressure_kpa,
                "generator_steps": [list(s) for s in self.generator_steps],
                "bleed_steps": [list(s) for s in self.bleed_steps],
                "cooldown_at_s": self.cooldown_at_s, "shutdown_at_s": self.shutdown_at_s}


def _steps(rng: np.random.Generator, t_lo: float, t_hi: float, count: int, lo: float, hi: float,
           resolution: float, end_off: bool) -> list[tuple[float, float]]:
    """`count` on/level changes at sorted random times in [t_lo, t_hi]; the last returns to 0 if `end_off`."""
    k = count + (1 if end_off else 0)
    times = np.sort(rng.uniform(t_lo, t_hi, size=k))
    # keep steps at least 4 s apart so each settles a little
    for i in range(1, k):
        times[i] = max(times[i], times[i - 1] + 4.0)
    levels = [round(float(rng.uniform(lo, hi)) / resolution) * resolution for _ in range(count)]
    out = [(round(float(t), 2), v) for t, v in zip(times[:count], levels)]
    if end_off:
        out.append((round(float(times[-1]), 2), 0.0))
    return [(t, v) for t, v in out if t < t_hi + 8.0]


def profile_limits(apu_type: dict[str, Any] | None) -> dict[str, Any]:
    """PROFILE_LIMITS with the type's own [profile] values in place of the defaults (unknown keys refused)."""
    own = (apu_type or {}).get("profile", {})
    unknown = sorted(set(own) - set(PROFILE_LIMITS))
    if unknown:
        raise UsageError(f"[profile] {', '.join(unknown)}: unknown; use {', '.join(PROFILE_LIMITS)}")
    return {**PROFILE_LIMITS, **own}


def draw_profile(rng: np.random.Generator, duration_s: float = 150.0,
                 limits: dict[str, Any] | None = None) -> Profile:
    """A random cycle of `duration_s` within `limits` (default PROFILE_LIMITS; see profile_limits), the same
    profile for the same rng state."""
    L = PROFILE_LIMITS if limits is None else limits
    inlet = round(float(rng.uniform(*L["inlet_temp_k"])), 2)
    pamb = round(float(rng.uniform(*L["ambient_pressure_kpa"])), 2)
    n_gen = int(rng.integers(L["generator_steps"][0], L["generator_steps"][1] + 1))
    n_bleed = int(rng.integers(L["bleed_steps"][0], L["bleed_steps"][1] + 1))
    cooldown_len = float(rng.uniform(*L["cooldown_s"]))
    before_end = float(rng.uniform(*L["shutdown_before_end_s"]))
    if duration_s >= MIN_FULL_CYCLE_S:
        shutdown = round(duration_s - before_end, 2)
        cooldown = round(shutdown - cooldown_len, 2)
        load_end = cooldown - 2.0
    else:
        shutdown = cooldown = None
        load_end = duration_s
    first = L["first_load_s"]
    gen: list[tuple[float, float]] = []
    bleed: list[tuple[float, float]] = []
    if load_end - first > 8.0:
        gen = _steps(rng, first, load_end - 4.0, n_gen, *L["generator_kw"], 1.0, end_off=False)
        bleed = _steps(rng, first + 2.0, load_end - 4.0, n_bleed, *L["bleed_pct"], 0.5, end_off=True)
    return Profile(duration_s=duration_s, inlet_temp_k=inlet, ambient_pressure_kpa=pamb, generator_steps=gen,
                   bleed_steps=bleed, cooldown_at_s=cooldown, shutdown_at_s=shutdown)
