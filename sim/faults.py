"""Fault injection: the faults of design.md with onset, ramp and magnitude.

Fault level (0..1): lambda(t) = clip((t - onset) / ramp, 0, 1) (a step when ramp = 0); hung_start is
1 from the start until the APU reaches 95 % speed; a sensor bias is a step at onset, a drift a ramp
over `ramp_s`, a stuck sensor freezes its reading at onset.

The physical signature of each (what the gateway may rely on; see PLANT_EFFECTS in effects()):

- egt_overtemp (magnitude M = EGT excess in K at full power): the turbine's shaft work falls by the
  factor 1 / (1 + 0.0005 * M * lambda) (the governor holds speed, so fuel rises ~0.5 % per 10 K), and
  the unextracted heat adds egt_excess = c * M * lambda * W_f / W_f,full to EGT, c chosen so that at full
  power (100 % speed, rated generator load, full bleed, ISA) the total EGT excess is M.
- hung_start (M = fraction of starter / light-off torque lost): start only, see sim.plant.
- oil_pressure_drop (M kPa below the speed schedule at 100 %): p_oil -= M * lambda * n^2;
  oil temperature rises by 0.05 * M * lambda degC.
- fuel_flow_anomaly (M = metering error fraction): delivered fuel = valve * (1 + M * lambda); the governor
  re-trims the command (APU_Control.FuelCommand) so speed holds.
- high_vibration (M mm/s above the speed schedule at 100 %): vibration += M * lambda * n^2.
- sensor_fault (sensor, kind bias|drift|stuck, M in sigmas of that sensor's nominal noise): the
  reading only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gateway.contract import FAULTS, MEASURED_NAMES
from gateway.errors import UsageError
from sim.plant import FaultEffects, HEALTHY

SENSOR_KINDS: tuple[str, ...] = ("bias", "drift", "stuck")
FUEL_PER_K = 0.0005          # egt_overtemp: fractional fuel rise per K of EGT excess
OIL_TEMP_PER_KPA = 0.05      # oil_pressure_drop: degC of oil temperature rise per kPa of pressure drop

# Default (incipient) magnitude ranges and ramps, seconds. fuel_flow_anomaly takes a random sign.
MAGNITUDE_RANGES: dict[str, tuple[float, float]] = {
    "egt_overtemp": (20.0, 80.0),        # K at full power
    "hung_start": (0.35, 0.7),           # fraction of starter/light-off torque lost
    "oil_pressure_drop": (25.0, 90.0),   # kPa at 100 % speed
    "fuel_flow_anomaly": (0.04, 0.15),   # metering error fraction (either sign)
    "high_vibration": (0.6, 4.0),        # mm/s at 100 % speed
    "sensor_fault": (2.0, 6.0),          # sigmas of the sensor's noise
}
RAMP_RANGES: dict[str, tuple[float, float]] = {
    "egt_overtemp": (2.0, 20.0),
    "hung_start": (0.0, 0.0),
    "oil_pressure_drop": (2.0, 20.0),
    "fuel_flow_anomaly": (2.0, 20.0),
    "high_vibration": (2.0, 20.0),
    "sensor_fault": (0.0, 0.0),         # bias: step; stuck: freeze
    "sensor_fault.drift": (20.0, 60.0),
}
ONSET_FRACTION = (0.25, 0.70)   # a fault's default onset is drawn in this fraction of the duration ...
EARLIEST_ONSET_S = 40.0         # ... and not before the start is over (except hung_start: 0)

# The evaluation's onset phases: a fault can be there at any time of a cycle.
ONSET_PHASES: tuple[str, ...] = ("poweron", "start", "run", "cooldown")
START_WINDOW_S = (3.0, 25.0)    # onsets "in the start": after the first light-off, before the start ends (~33 s)
START_RAMP_MAX_S = 10.0


def onset_in_phase(phase: str, rng: np.random.Generator, profile, duration_s: float,
                   ramp_range: tuple[float, float]) -> tuple[float, float]:
    """(onset, ramp) of a fault that begins in `phase` of a cycle with this operating profile:
    poweron  already there when the APU is started (onset 0, no ramp: the unit arrives with it);
    start    during the start, ramping over at most 10 s;
    run      in running and load steps (40 s to the cool-down), the fault's own ramp range;
    cooldown within the cool-down (the loads off, 100 % speed), ramping over at most 2 s."""
    u, v = float(rng.random()), float(rng.random())
    lo_r, hi_r = ramp_range
    if phase == "poweron":
        return 0.0, 0.0
    if phase == "start":
        a, b = START_WINDOW_S
        return round(a + u * (b - a), 3), round(min(lo_r + v * (hi_r - lo_r), START_RAMP_MAX_S), 3)
    end_run = profile.cooldown_at_s if profile.cooldown_at_s is not None else duration_s
    if phase == "run":
        a, b = EARLIEST_ONSET_S, max(EARLIEST_ONSET_S, end_run - 10.0)
        return round(a + u * (b - a), 3), round(lo_r + v * (hi_r - lo_r), 3)
    if phase == "cooldown":
        if profile.cooldown_at_s is None or profile.shutdown_at_s is None:
            raise UsageError("a cool-down onset needs a cycle with a cool-down (a longer --duration)")
        a, b = profile.cooldown_at_s + 1.0, max(profile.cooldown_at_s + 1.0, profile.shutdown_at_s - 6.0)
        return round(a + u * (b - a), 3), round(min(lo_r + v * (hi_r - lo_r), 2.0), 3)
    raise UsageError(f"onset phase {phase!r}: use one of {', '.join(ONSET_PHASES)}")


@dataclass(frozen=True)
class FaultSpec:
    """One injected fault. name in gateway.contract.FAULTS."""

    name: str
    onset_s: float = 0.0
    ramp_s: float = 0.0
    magnitude: float = 0.0
    sensor: str | None = None   # sensor_fault only: one of MEASURED_NAMES
    kind: str | None = None     # sensor_fault only: bias | drift | stuck

    def __post_init__(self) -> None:
        check_fault(self.name, self.sensor, self.kind, self.ramp_s, self.onset_s)

    def level(self, t: float) -> float:
        """lambda(t) in 0..1 (hung_start: see the scenario, which ends it when the start completes)."""
        if t < self.onset_s:
            return 0.0
        ramp = self.ramp_s
        if self.name == "sensor_fault" and self.kind != "drift":
            ramp = 0.0
        if ramp <= 0.0:
            return 1.0
        x = (t - self.onset_s) / ramp
        return 1.0 if x >= 1.0 else x


def check_fault(name: str, sensor: str | None, kind: str | None, ramp_s: float = 0.0,
                onset_s: float = 0.0) -> None:
    if name not in FAULTS:
        raise UsageError(f"--fault {name!r}: unknown fault; use one of {', '.join(FAULTS)}")
    if name == "sensor_fault":
        if sensor not in MEASURED_NAMES:
            raise UsageError(f"--sensor {sensor!r}: sensor_fault needs one of {', '.join(MEASURED_NAMES)}")
        if kind not in SENSOR_KINDS:
            raise UsageError(f"--kind {kind!r}: sensor_fault needs one of {', '.join(SENSOR_KINDS)}")
    if ramp_s < 0:
        raise UsageError(f"--ramp {ramp_s}: must be >= 0 s")
    if onset_s < 0:
        raise UsageError(f"--onset {onset_s}: must be >= 0 s")


def draw_fault(name: str, rng: np.random.Generator, duration_s: float, *, onset_s: float | None = None,
               ramp_s: float | None = None, magnitude: float | None = None, sensor: str | None = None,
               kind: str | None = None) -> FaultSpec:
    """A fault with the given fields, the missing ones drawn in the default (incipient) ranges.

    The draws happen in a fixed order whatever is given, so one field given leaves the others as drawn.
    """
    if name not in FAULTS:
        raise UsageError(f"--fault {name!r}: unknown fault; use one of {', '.join(FAULTS)}")
    lo_f, hi_f = ONSET_FRACTION
    lo = max(lo_f * duration_s, min(EARLIEST_ONSET_S, 0.5 * duration_s))
    hi = max(lo, hi_f * duration_s)
    d_onset = float(rng.uniform(lo, hi))
    d_mag = float(rng.uniform(*MAGNITUDE_RANGES[name]))
    d_sign = 1.0 if rng.random() < 0.5 else -1.0
    d_sensor = MEASURED_NAMES[int(rng.integers(len(MEASURED_NAMES)))]
    d_kind = SENSOR_KINDS[int(rng.integers(len(SENSOR_KINDS)))]
    d_u = float(rng.random())
    if name == "fuel_flow_anomaly":
        d_mag *= d_sign
    if name == "hung_start":
        d_onset = 0.0
    if name == "sensor_fault":
        sensor = sensor or d_sensor
        kind = kind or d_kind
        rr = RAMP_RANGES["sensor_fault.drift"] if kind == "drift" else RAMP_RANGES["sensor_fault"]
    else:
        sensor = kind = None
        rr = RAMP_RANGES[name]
    d_ramp = rr[0] + d_u * (rr[1] - rr[0])
    return FaultSpec(name=name, onset_s=round(d_onset if onset_s is None else float(onset_s), 3),
                     ramp_s=round(d_ramp if ramp_s is None else float(ramp_s), 3),
                     magnitude=round(d_mag, 4) if magnitude is None else float(magnitude), sensor=sensor, kind=kind)


class PlantFaults:
    """Maps a FaultSpec and its level to the plant's FaultEffects (no sensor faults: see sim.sensors)."""

    def __init__(self, spec: FaultSpec | None, egt_far_gain_k: float, far_full: float) -> None:
        self.spec = spec
        # egt_overtemp: share of M that comes from the heat left in the gas (the rest from the extra fuel)
        self.egt_direct = 1.0 - egt_far_gain_k * far_full * FUEL_PER_K
        self._fx = FaultEffects()

    def effects(self, level: float) -> FaultEffects:
        spec = self.spec
        if spec is None or level <= 0.0 or spec.name == "sensor_fault":
            return HEALTHY
        fx = self._fx
        m = spec.magnitude * level
        name = spec.name
        if name == "egt_overtemp":
            fx.turbine_efficiency = 1.0 / (1.0 + FUEL_PER_K * m)
            fx.egt_excess_k = self.egt_direct * m / (1.0 + FUEL_PER_K * spec.magnitude)
        elif name == "hung_start":
            fx.starter_loss = m
        elif name == "oil_pressure_drop":
            fx.oil_drop_kpa = m
            fx.oil_temp_rise_degc = OIL_TEMP_PER_KPA * m
        elif name == "fuel_flow_anomaly":
            fx.metering_error = m
        elif name == "high_vibration":
            fx.vibration_excess_mm_s = m
        return fx
