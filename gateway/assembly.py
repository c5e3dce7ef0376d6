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

from gateway.codec.decode import DecodedFrame
from gateway.contract import AUX_NAMES, AUXILIARY, INPUTS, MEASURED, cycle_time_s
from gateway.records import MeasurementVector, all_finite


_NAN = math.nan


class Assembler:
    """Latest value and time per channel in plain lists (y, u, aux order), and the vector as lists.

    At ~4 frames per step, per-element numpy assignment and small-array ufuncs cost more than
    the work: values and times are Python floats, and a vector is three loops over them.
    """

    def __init__(self, db, step_s: float = 0.02, stale_factor: float = 2.5, max_gap_s: float = 5.0):
        self.step_s = step_s
        self.max_gap_s = max_gap_s
        # message -> [(signal, kind, index)]; kind 0 = y, 1 = u, 2 = aux
        self.slots: dict[str, list[tuple[str, int, int]]] = {}
        for kind, table in ((0, MEASURED), (1, INPUTS), (2, AUXILIARY)):
            for idx, (_, msg, sig, _) in enumerate(table):
                self.slots.setdefault(msg, []).append((sig, kind, idx))
        self.stale_s = {m: stale_factor * (cycle_time_s(db.get_message_by_name(m)) or 1.0) for m in self.slots}
        n_y, n_u, n_a = len(MEASURED), len(INPUTS), len(AUXILIARY)
        self.values = [[_NAN] * n_y, [_NAN] * n_u, [_NAN] * n_a]
        self.times = [[-math.inf] * n_y, [-math.inf] * n_u, [-math.inf] * n_a]
        self.limits = [[0.0] * n_y, [0.0] * n_u, [0.0] * n_a]
        for msg, slots in self.slots.items():
            for _, kind, idx in slots:
                self.limits[kind][idx] = float(self.stale_s[msg])
        self._min_limit_y, self._min_limit_u = min(self.limits[0]), min(self.limits[1])
        # message -> [(signal, values list, times list, index)]: the lists themselves, no lookup per frame
        self._targets = {msg: [(sig, self.values[kind], self.times[kind], idx) for sig, kind, idx in slots]
                         for msg, slots in self.slots.items()}
        self.last_step_t: float | None = None
        self.clock = -math.inf  # latest frame time seen

    def restart_clock(self) -> None:
        """A new time base: every value counts as never seen, the next frame steps."""
        self.clock = -math.inf
        self.last_step_t = None
        for times in self.times:
            times[:] = [-math.inf] * len(times)

    def invalidate(self, message: str) -> None:
        """Forget a message's values (its frame failed a check): its channels go invalid until the next good one."""
        for _, kind, idx in self.slots.get(message, ()):
            self.values[kind][idx] = _NAN

    def add(self, frame: DecodedFrame) -> MeasurementVector | None:
        """Take a decoded, checked frame; return a vector when this frame completes a step."""
        return self.add_values(frame.name, frame.t, frame.values)

    def add_values(self, name: str, t: float, vals: dict) -> MeasurementVector | None:
        """`add` of a frame given as its message name, time and decoded values (the pipeline's
        per-frame call: it has these from FastDecoder.decode_fields, without a DecodedFrame)."""
        targets = self._targets.get(name)
        if targets is None:
            return None
        for sig, values, times, idx in targets:
            v = vals.get(sig)
            if v is None:
                values[idx] = _NAN
            else:
                values[idx] = float(v)
                times[idx] = t
        if t > self.clock:
            self.clock = t
        else:
            return None  # a late (reordered) frame updates values but never triggers a step
        last = self.last_step_t
        if last is None or t - last >= self.step_s - 1e-9 or t - last < 0:
            self.last_step_t = t
            return self.vector(t)
        return None

    def vector(self, t: float) -> MeasurementVector:
        # A value is used while younger than its limit, else NaN; it is valid when used and not NaN
        # (the arrays' y == y). No arrays: the vector makes them if asked.
        (vy, vu, va), (ty, tu, ta), (ly, lu, la) = self.values, self.times, self.limits
        yl, vl = self._channels(t, vy, ty, ly, self._min_limit_y)
        ul, uvl = self._channels(t, vu, tu, lu, self._min_limit_u)
        aux = {}
        for name, v, tm, lim in zip(AUX_NAMES, va, ta, la):
            aux[name] = v if t - tm <= lim and v == v else None
        return MeasurementVector(t, yl, vl, ul, uvl, aux)

    @staticmethod
    def _channels(t: float, values: list, times: list, limits: list, min_limit: float) -> tuple:
        """(values used at t, NaN where stale; valid flags: used and not NaN), as tuples.

        A value is used while t - (its time) <= its limit. The usual step, every value fresh and
        finite, is told at once by the oldest time against the smallest limit (t - tm <= t - min(times))
        and all_finite."""
        if t - min(times) <= min_limit and all_finite(values):
            return tuple(values), (True,) * len(values)
        used = [v if t - tm <= lim else _NAN for v, tm, lim in zip(values, times, limits)]
        return tuple(used), tuple(v == v for v in used)
