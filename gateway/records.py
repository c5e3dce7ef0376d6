"""The data that flows between the pipeline's stages (plain values, no I/O)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gateway.contract import INPUT_NAMES, MEASURED_NAMES, MODES


@dataclass(slots=True)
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
    """

    t: float
    y: np.ndarray
    valid: np.ndarray
    u: np.ndarray
    u_valid: np.ndarray
    aux: dict = field(default_factory=dict)
    # (y, valid, u, u_valid) as lists, kept by whoever built them (the assembler) or made on the
    # first call of lists(): the per-step consumers work on Python floats, not numpy scalars
    _lists: tuple | None = field(default=None, repr=False, compare=False)

    def lists(self) -> tuple[list, list, list, list]:
        """(y, valid, u, u_valid) as lists of floats and bools (the same values as the arrays)."""
        c = self._lists
        if c is None:
            c = self._lists = (np.asarray(self.y, float).tolist(), np.asarray(self.valid, bool).tolist(),
                               np.asarray(self.u, float).tolist(), np.asarray(self.u_valid, bool).tolist())
        return c

    def hold_inputs(self, held: list) -> None:
        """held[i] = u[i] where u[i] is valid and finite: the last valid value of each input is held."""
        _, _, u, u_valid = self.lists()
        i = 0
        for v in u:
            if v - v == 0.0 and u_valid[i]:           # finite (inf - inf and NaN - NaN are NaN) and valid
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
