"""The ECU's sensors: Gaussian noise, rare impulsive outliers, sensor faults (quantisation is the DBC's).

    reading = lagged true value + sigma * noise_scale * z + outlier (+ bias | drift) , or frozen (stuck)

z ~ N(0, 1) per sample; an outlier (EMI) hits a sample with probability outlier_rate and adds
+-U(5, 10) sigma. Noise is drawn up front, per sensor, from the scenario's noise stream, so a run is
reproducible byte for byte and a fault does not change the noise of the same-seed healthy run. The
sigmas (sim/types/*.toml [sensors]) make the raw RMSE against truth on a healthy cycle the paper's raw
row (820 rpm, 12.4 K, 18.7 kPa) with the outliers included.
"""

from __future__ import annotations

import itertools
from typing import Callable

import numpy as np

from sim.faults import FaultSpec

# sensor name -> key of its sigma in the type file's [sensors] table
SIGMA_KEYS: dict[str, str] = {
    "rotor_speed": "rotor_speed_sigma_rpm",
    "egt": "egt_sigma_k",
    "oil_pressure": "oil_pressure_sigma_kpa",
    "fuel_flow": "fuel_flow_sigma_kgh",
    "vibration": "vibration_sigma_mm_s",
    "oil_temp": "oil_temp_sigma_degc",
    "inlet_temp": None,
    "ambient_pressure": None,
}
AMBIENT_SIGMA = {"inlet_temp": 0.1, "ambient_pressure": 0.05}   # K, kPa (ambient probes are quiet)


def nominal_sigma(apu_type: dict, sensor: str) -> float:
    key = SIGMA_KEYS[sensor]
    return AMBIENT_SIGMA[sensor] if key is None else float(apu_type["sensors"][key])


class Sensor:
    """One channel: pre-drawn noise and outliers for `count` samples, plus an optional sensor fault."""

    __slots__ = ("name", "noise", "i", "fault", "fault_sigma", "frozen")

    def __init__(self, name: str, count: int, sigma: float, rng: np.random.Generator, outlier_rate: float,
                 outlier_range: tuple[float, float], fault: FaultSpec | None, fault_sigma: float) -> None:
        self.name = name
        z = rng.standard_normal(count)
        hit = rng.random(count) < outlier_rate
        size = rng.uniform(*outlier_range, size=count) * np.where(rng.random(count) < 0.5, -1.0, 1.0)
        self.noise: list[float] = (sigma * (z + np.where(hit, size, 0.0))).tolist()
        self.i = 0
        self.fault = fault if (fault is not None and fault.name == "sensor_fault" and fault.sensor == name) else None
        self.fault_sigma = fault_sigma
        self.frozen: float | None = None

    def read(self, value: float, t: float) -> float:
        i = self.i
        self.i = i + 1
        r = value + (self.noise[i] if i < len(self.noise) else 0.0)
        f = self.fault
        if f is not None and t >= f.onset_s:
            if f.kind == "stuck":
                if self.frozen is None:
                    self.frozen = r
                return self.frozen
            r += f.magnitude * self.fault_sigma * f.level(t)
        return r

    def reader(self) -> Callable[[float, float], float]:
        """A callable (value, t) -> the reading `read` would give; it takes the channel over from here
        (mix no read() calls with it). Without a fault on this channel: value + the next noise sample
        (0.0 once the drawn samples are used up, as read() adds) by a C-level next() instead of read()'s
        index and fault checks."""
        if self.fault is not None:
            return self.read
        nxt = itertools.chain(self.noise[self.i:], itertools.repeat(0.0)).__next__
        return lambda value, t: value + nxt()


class SensorBank:
    """All the ECU's sensors of one run. counts: sensor -> number of samples the frame schedule takes."""

    def __init__(self, apu_type: dict, counts: dict[str, int], rng: np.random.Generator, noise_scale: float,
                 fault: FaultSpec | None) -> None:
        se = apu_type["sensors"]
        rate = float(se["outlier_rate"]) if noise_scale > 0 else 0.0
        rng_out = (float(se["outlier_min_sigma"]), float(se["outlier_max_sigma"]))
        self.sensors: dict[str, Sensor] = {}
        for name in SIGMA_KEYS:  # fixed order: the noise stream is consumed the same way every run
            sig = nominal_sigma(apu_type, name)
            self.sensors[name] = Sensor(name, counts.get(name, 0), sig * noise_scale, rng, rate, rng_out, fault, sig)

    def read(self, name: str, value: float, t: float) -> float:
        return self.sensors[name].read(value, t)
