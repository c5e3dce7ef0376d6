"""The data that flows between the pipeline's stages (plain values, no I/O)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from gateway.contract import INPUT_NAMES, MEASURED_NAMES, MODES


class MadeOnAccess:
    """A record's value made on its first access from what the record kept, then stored in the slot
    named "_" + the attribute's name (None there until made). (Used by DiagnosisStep in
    gateway.diagnosis.diagnoser; MeasurementVector no longer has one.)"""

    def __init__(self, make):
        self.make = make

    def __set_name__(self, owner, name):
        self.slot = "_" + name

    def __get__(self, obj, cls=None):
        if obj is None:
            return self
        v = getattr(obj, self.slot)
        if v is None:
            v = self.make(obj)
            setattr(obj, self.slot, v)
        return v


def all_finite(values: list) -> bool:
    """Every value finite, by one sum (NaN or infinite when one is; a sum of finite values that
    overflows says False too: callers then take their per-value path, which decides right)."""
    total = sum(values)
    return math.isfinite(total)


@dataclass(frozen=True, slots=True)
class MeasurementVector:
    """One estimator step's worth of measurements, assembled from frames of several rates.

    t        time in s of the frame that completed the vector (the frame's own timestamp:
             bus time live, recorded time in a replay), never the arrival order
    y        5 floats, MEASURED_NAMES order, engineering units; NaN where not valid
    valid    5 bools: fresh (younger than its message's staleness limit), in the DBC range,
             not the "not available" raw value, and from a frame that passed its E2E check
    u        8 floats, INPUT_NAMES order (mode as its raw index); NaN where unknown
    u_valid  8 bools, as `valid` for u
    aux      other decoded channels (oil_temp): name -> float or None

    Plain values (tuples of floats and bools). Numpy arrays only by explicit conversion:
    `MeasurementVector.from_arrays(...)` and `vector.arrays()`.
    """

    t: float
    y: tuple[float, ...]
    valid: tuple[bool, ...]
    u: tuple[float, ...]
    u_valid: tuple[bool, ...]
    aux: dict = field(default_factory=dict)

    @classmethod
    def from_arrays(cls, t: float, y, valid, u, u_valid, aux: dict | None = None) -> "MeasurementVector":
        """A vector from array-likes (numpy arrays, lists): their values as plain floats and bools."""
        return cls(float(t), tuple(np.asarray(y, float).tolist()), tuple(np.asarray(valid, bool).tolist()),
                   tuple(np.asarray(u, float).tolist()), tuple(np.asarray(u_valid, bool).tolist()),
                   dict(aux or {}))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(y, valid, u, u_valid) as new numpy arrays (float, bool, float, bool)."""
        return (np.array(self.y, float), np.array(self.valid, bool), np.array(self.u, float),
                np.array(self.u_valid, bool))

    def lists(self) -> tuple[tuple, tuple, tuple, tuple]:
        """(y, valid, u, u_valid): the four sequences, for the consumers that unpack them together."""
        return self.y, self.valid, self.u, self.u_valid

    def y_all_usable(self) -> bool:
        """Every channel valid and finite (the usual vector)."""
        return all_finite(self.y) and False not in self.valid

    def held_inputs(self, previous: Sequence[float]) -> list[float]:
        """A new list: u[i] where u[i] is valid and finite, else previous[i] (the last valid value of
        each input is held); entries of `previous` beyond the inputs are kept as they are."""
        n = len(self.u)
        if all_finite(self.u) and False not in self.u_valid:   # the usual vector: every input taken
            return [*self.u, *previous[n:]]
        held = list(previous)
        for i, (v, ok) in enumerate(zip(self.u, self.u_valid)):
            if ok and math.isfinite(v):
                held[i] = v
        return held

    def hold_inputs(self, held: list) -> None:
        """held[:] = held_inputs(held), for a caller that keeps one list it passes on
        (gateway.diagnosis.diagnoser); new code takes the list held_inputs returns."""
        held[:] = self.held_inputs(held)

    def as_dict(self) -> dict:
        """The /apu/measurement record: {"t", <measured>: y or None, <inputs>: u or None, "mode_name",
        <aux>} (gateway.recording.jsontext writes the same record as text)."""
        d = {"t": self.t}
        for n, v, ok in zip(MEASURED_NAMES, self.y, self.valid):
            d[n] = v if ok else None
        for n, v, ok in zip(INPUT_NAMES, self.u, self.u_valid):
            d[n] = v if ok else None
        u, u_valid = self.u, self.u_valid
        d["mode_name"] = MODES[int(u[0])] if u_valid[0] and 0 <= int(u[0]) < len(MODES) else None
        d.update(self.aux)
        return d
