"""The ECU's sensors: Gaussian noise, rare impulsive outliers, sensor faults (quantisation is the DBC's).

    reading = lagged true value + sigma * noise_scale * z + outlier (+ bias | drift) , or frozen (stuck)

z ~ N(0, 1) per sample; an outlier (EMI) hits a sample with probability outlier_rate and adds
+-U(5, 10) sigma. Noise is drawn up front, per sensor, from the scenario's noise stream, so a run is
reproducible byte for byte and a fault does not change the noise of the same-seed healthy run. The
sigmas (sim/types/*.toml [sensors]) make the raw RMSE against truth on a healthy cycle the paper's raw
row (820 rpm, 12.4 K, 18.7 kPa) with the outliers included.

A type may shape a channel's noise (NoiseShape, from its [sensors] keys {sensor}_noise_tau_s,
{sensor}_wander, noise_coloured_fraction, wander_tau_s; apu131 has none: white only):

    noise = sigma * (sqrt(1 - f) * z + sqrt(f) * c + outlier) + w
    c_k = a c_(k-1) + sqrt(1 - a^2) z'_k,  a = exp(-T / tau)           coloured (first-order filtered), unit variance
    w_k = clip(b_k, -W, W),  b_k = a_w b_(k-1) + sqrt(1 - a_w^2) (W / 2) z''_k,  a_w = exp(-T / tau_w)
                                                                        slow wander within the tolerance +-W

(T the channel's sample period, f the coloured share of the variance; z' and z'' are drawn after the
white noise and outliers, from the same stream.)
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.signal import lfilter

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


@dataclass(frozen=True)
class NoiseShape:
    """How one channel's noise departs from white (see the module docstring)."""

    coloured_fraction: float   # f: share of the noise variance that is first-order filtered
    tau_s: float               # tau: its correlation time, s
    wander_bound: float        # W: the slow wander stays within +-W (the sensor's tolerance), sensor units
    wander_tau_s: float        # tau_w: the wander's correlation time, s
    period_s: float            # T: the channel's sample period, s


def noise_shape(apu_type: dict, sensor: str, period_s: float | None, scale: float = 1.0) -> NoiseShape | None:
    """The channel's NoiseShape from the type's [sensors] table (None: white noise only); the wander
    bound multiplied by `scale` (the run's noise_scale)."""
    se = apu_type["sensors"]
    tau = se.get(f"{sensor}_noise_tau_s")
    if tau is None or period_s is None:
        return None
    return NoiseShape(float(se["noise_coloured_fraction"]), float(tau), float(se.get(f"{sensor}_wander", 0.0)) * scale,
                      float(se["wander_tau_s"]), float(period_s))


def coloured_noise(z: np.ndarray, a: float) -> np.ndarray:
    """c_0 = z_0, c_k = a c_(k-1) + sqrt(1 - a^2) z_k: AR(1) noise of unit variance (z ~ N(0, 1)), lag-1
    autocorrelation a, i.e. white noise through a first-order low-pass, started in its stationary state."""
    c = np.array(z, dtype=float)
    if len(c) > 1:
        c[1:] = lfilter([math.sqrt(1.0 - a * a)], [1.0, -a], c[1:], zi=[a * c[0]])[0]
    return c


def bounded_wander(z: np.ndarray, a: float, bound: float) -> np.ndarray:
    """A slow mean-reverting random walk (Ornstein-Uhlenbeck, stationary sd bound / 2, lag-1
    autocorrelation a) clipped to +-bound: a sensor's drift within its tolerance."""
    return np.clip(0.5 * bound * coloured_noise(z, a), -bound, bound)


def shaped_noise(z: np.ndarray, shape: NoiseShape, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(sqrt(1 - f) z + sqrt(f) c, w) for unit white noise z: the unit-variance part and the wander."""
    count = len(z)
    f = shape.coloured_fraction
    c = coloured_noise(rng.standard_normal(count), math.exp(-shape.period_s / shape.tau_s))
    w = bounded_wander(rng.standard_normal(count), math.exp(-shape.period_s / shape.wander_tau_s), shape.wander_bound)
    return math.sqrt(1.0 - f) * z + math.sqrt(f) * c, w


class Sensor:
    """One channel: pre-drawn noise and outliers for `count` samples, plus an optional sensor fault."""

    __slots__ = ("name", "noise", "i", "fault", "fault_sigma", "frozen")

    def __init__(self, name: str, count: int, sigma: float, rng: np.random.Generator, outlier_rate: float,
                 outlier_range: tuple[float, float], fault: FaultSpec | None, fault_sigma: float,
                 shape: NoiseShape | None = None) -> None:
        self.name = name
        z = rng.standard_normal(count)
        hit = rng.random(count) < outlier_rate
        size = rng.uniform(*outlier_range, size=count) * np.where(rng.random(count) < 0.5, -1.0, 1.0)
        if shape is None:
            self.noise: list[float] = (sigma * (z + np.where(hit, size, 0.0))).tolist()
        else:
            unit, wander = shaped_noise(z, shape, rng)
            self.noise = (sigma * (unit + np.where(hit, size, 0.0)) + wander).tolist()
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
    """All the ECU's sensors of one run. counts: sensor -> number of samples the frame schedule takes;
    periods: sensor -> its sample period, s (for a type's shaped noise; None: white noise only)."""

    def __init__(self, apu_type: dict, counts: dict[str, int], rng: np.random.Generator, noise_scale: float,
                 fault: FaultSpec | None, periods: dict[str, float] | None = None) -> None:
        se = apu_type["sensors"]
        rate = float(se["outlier_rate"]) if noise_scale > 0 else 0.0
        rng_out = (float(se["outlier_min_sigma"]), float(se["outlier_max_sigma"]))
        self.sensors: dict[str, Sensor] = {}
        for name in SIGMA_KEYS:  # fixed order: the noise stream is consumed the same way every run
            sig = nominal_sigma(apu_type, name)
            shape = noise_shape(apu_type, name, (periods or {}).get(name), noise_scale)
            self.sensors[name] = Sensor(name, counts.get(name, 0), sig * noise_scale, rng, rate, rng_out, fault, sig,
                                        shape)

    def read(self, name: str, value: float, t: float) -> float:
        return self.sensors[name].read(value, t)
