"""Assembly: frames of different rates -> measurement vectors at the estimator's step.

The assembler keeps the latest usable value of every channel with the timestamp
of the frame that carried it. A vector is emitted when a frame arrives at least
`step_s` after the previous vector; its time is that frame's timestamp (frame
time, never arrival order or the host clock). A channel is valid in the vector
when it has a value that passed the frame's checks and is younger than
`stale_factor` x its message's cycle time; otherwise it is NaN and invalid, so
the estimator leaves it out of that update.
"""

from __future__ import annotations

import math

import numpy as np

from gateway.codec.decode import DecodedFrame
from gateway.contract import AUXILIARY, INPUTS, MEASURED, cycle_time_s
from gateway.records import MeasurementVector


class Assembler:
    def __init__(self, db, step_s: float = 0.02, stale_factor: float = 2.5, max_gap_s: float = 5.0):
        self.step_s = step_s
        self.max_gap_s = max_gap_s
        # (message, signal) -> (array id, index); 0 = y, 1 = u, 2 = aux
        self.slots: dict[str, list[tuple[str, int, int]]] = {}
        for kind, table in ((0, MEASURED), (1, INPUTS), (2, AUXILIARY)):
            for idx, (_, msg, sig, _) in enumerate(table):
                self.slots.setdefault(msg, []).append((sig, kind, idx))
        self.stale_s = {m: stale_factor * (cycle_time_s(db.get_message_by_name(m)) or 1.0) for m in self.slots}
        n_y, n_u, n_a = len(MEASURED), len(INPUTS), len(AUXILIARY)
        self.values = [np.full(n_y, np.nan), np.full(n_u, np.nan), np.full(n_a, np.nan)]
        self.times = [np.full(n_y, -math.inf), np.full(n_u, -math.inf), np.full(n_a, -math.inf)]
        self.limits = [np.zeros(n_y), np.zeros(n_u), np.zeros(n_a)]
        for msg, slots in self.slots.items():
            for _, kind, idx in slots:
                self.limits[kind][idx] = self.stale_s[msg]
        self.last_step_t: float | None = None
        self.clock = -math.inf  # latest frame time seen

    def invalidate(self, message: str) -> None:
        """Forget a message's values (its frame failed a check): its channels go invalid until the next good one."""
        for _, kind, idx in self.slots.get(message, ()):
            self.values[kind][idx] = np.nan

    def add(self, frame: DecodedFrame) -> MeasurementVector | None:
        """Take a decoded, checked frame; return a vector when this frame completes a step."""
        slots = self.slots.get(frame.name)
        if slots is None:
            return None
        t = frame.t
        vals = frame.values
        for sig, kind, idx in slots:
            v = vals.get(sig)
            if v is None:
                self.values[kind][idx] = np.nan
            else:
                self.values[kind][idx] = v
                self.times[kind][idx] = t
        if t > self.clock:
            self.clock = t
        else:
            return None  # a late (reordered) frame updates values but never triggers a step
        if self.last_step_t is None or t - self.last_step_t >= self.step_s - 1e-9 or t - self.last_step_t < 0:
            self.last_step_t = t
            return self.vector(t)
        return None

    def vector(self, t: float) -> MeasurementVector:
        fresh = [(t - self.times[k]) <= self.limits[k] for k in range(3)]
        y = np.where(fresh[0], self.values[0], np.nan)
        u = np.where(fresh[1], self.values[1], np.nan)
        a = np.where(fresh[2], self.values[2], np.nan)
        aux = {name: (None if math.isnan(a[i]) else float(a[i])) for i, (name, *_rest) in enumerate(AUXILIARY)}
        return MeasurementVector(t, y, ~np.isnan(y), u, ~np.isnan(u), aux)
