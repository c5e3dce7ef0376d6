"""The data that flows between the pipeline's stages (plain values, no I/O)."""

from __future__ import annotations

import math
import numpy as np

from gateway.contract import INPUT_NAMES, MEASURED_NAMES, MODES


class MadeOnAccess:
    """A record's value made on its first access from what the record kept, then stored in the slot
    named "_" + the attribute's name (None there until made)."""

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


class MeasurementVector:
    """One estimator step's worth of measurements, assembled from frames of several rates.

    t        time in s of the frame that completed the vector (the frame's own timestamp:
             bus time live, recorded time in a replay), never the arrival order
    y        (5,) MEASURED_NAMES order, engineering units; NaN where not valid
    valid    (5,) bool: fresh (younger than its message's staleness limit), in the DBC range,
             not the "not available" raw value, and from a frame that passed its E2E check
    u        (8,) INPUT_NAMES order (mode as its raw index); NaN where unknown
    u_valid  (8,) bool, as `valid` for u
    aux      other decoded channels (oil_temp)

    Built from arrays (`MeasurementVector(t, y, valid, u, u_valid)`) or from lists
    (`MeasurementVector.of_lists`, the assembler's way): the per-step consumers read `lists()`, so
    the other form is made on its first access (a vector built from lists makes its arrays only
    if something asks for them; most are never asked).
    """

    __slots__ = ("t", "aux", "_y", "_valid", "_u", "_u_valid", "_lists", "_y_all_usable", "_u_all_usable")

    def __init__(self, t: float, y: np.ndarray, valid: np.ndarray, u: np.ndarray, u_valid: np.ndarray,
                 aux: dict | None = None, _lists: tuple | None = None):
        self.t, self._y, self._valid, self._u, self._u_valid = t, y, valid, u, u_valid
        self.aux = {} if aux is None else aux
        # (y, valid, u, u_valid) as lists, kept by whoever built them or made on the first call of
        # lists(): the per-step consumers work on Python floats, not numpy scalars
        self._lists = _lists
        self._y_all_usable = self._u_all_usable = None

    @classmethod
    def of_lists(cls, t: float, y: list, valid: list, u: list, u_valid: list, aux: dict,
                 y_all_usable: bool | None = None, u_all_usable: bool | None = None) -> "MeasurementVector":
        """A vector from its lists (floats, NaN where not valid; Python bools); arrays on demand.
        y_all_usable / u_all_usable: every channel / input valid and finite, when the builder knows
        it already (None: found on first asking)."""
        m = cls.__new__(cls)
        m.t, m.aux, m._lists = t, aux, (y, valid, u, u_valid)
        m._y = m._valid = m._u = m._u_valid = None
        m._y_all_usable, m._u_all_usable = y_all_usable, u_all_usable
        return m

    y = MadeOnAccess(lambda m: np.array(m._lists[0], float))
    valid = MadeOnAccess(lambda m: np.array(m._lists[1], bool))
    u = MadeOnAccess(lambda m: np.array(m._lists[2], float))
    u_valid = MadeOnAccess(lambda m: np.array(m._lists[3], bool))

    def y_all_usable(self) -> bool:
        """Every channel valid and finite (the usual vector; found once, or told by the builder)."""
        ok = self._y_all_usable
        if ok is None:
            y, valid, _, _ = self.lists()
            ok = self._y_all_usable = all_finite(y) and False not in valid
        return ok

    def __repr__(self) -> str:
        y, valid, u, u_valid = self.lists()
        return (f"MeasurementVector(t={self.t!r}, y={y!r}, valid={valid!r}, u={u!r}, u_valid={u_valid!r}, "
                f"aux={self.aux!r})")

    def lists(self) -> tuple[list, list, list, list]:
        """(y, valid, u, u_valid) as lists of floats and bools (the same values as the arrays)."""
        c = self._lists
        if c is None:
            c = self._lists = (np.asarray(self._y, float).tolist(), np.asarray(self._valid, bool).tolist(),
                               np.asarray(self._u, float).tolist(), np.asarray(self._u_valid, bool).tolist())
        return c

    def hold_inputs(self, held: list) -> None:
        """held[i] = u[i] where u[i] is valid and finite: the last valid value of each input is held."""
        _, _, u, u_valid = self.lists()
        ok = self._u_all_usable  # every input valid and finite (found once: three stages hold them)
        if ok is None:
            ok = self._u_all_usable = all_finite(u) and False not in u_valid
        if ok:                   # the usual vector: every input taken
            held[:len(u)] = u
            return
        i = 0
        for v in u:
            if math.isfinite(v) and u_valid[i]:
                held[i] = v
            i += 1

    def as_dict(self) -> dict:
        """The /apu/measurement record: {"t", <measured>: y or None, <inputs>: u or None, "mode_name",
        <aux>} (gateway.recording.jsontext writes the same record as text)."""
        d = {"t": self.t}
        y, valid, u, u_valid = self.lists()
        for n, v, ok in zip(MEASURED_NAMES, y, valid):
            d[n] = v if ok else None
        for n, v, ok in zip(INPUT_NAMES, u, u_valid):
            d[n] = v if ok else None
        d["mode_name"] = MODES[int(u[0])] if u_valid[0] and 0 <= int(u[0]) < len(MODES) else None
        d.update(self.aux)
        return d

    @staticmethod
    def empty(t: float) -> "MeasurementVector":
        return MeasurementVector(t, np.full(5, np.nan), np.zeros(5, bool), np.full(8, np.nan), np.zeros(8, bool))
