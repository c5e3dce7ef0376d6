"""The fast decode path: one plan per frame id, prepared once from the DBC.

cantools' `Database.decode_message` is general (any byte order, multiplexing,
choices) and costs about 2 us a frame. The ECU's messages are Intel-order
unsigned bit fields, so a frame decodes with one `int.from_bytes` and a shift and
mask per signal: raw = (payload >> start) & (2**length - 1), value = raw * factor
+ offset. Signals that need more (Motorola order, signed, float, multiplexed)
fall back to cantools for that message; tests check the two agree.

Each decoded frame also carries the checks that need no history: DLC against
the DBC length, the E2E CRC, "not available" raw values and values outside the
DBC's [minimum, maximum]. Checks that need history (rolling counters) are in
`gateway.codec.e2e.CounterMonitor`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cantools

from gateway.codec.e2e import crc_ok as _crc_ok
from gateway.contract import e2e_data_id


@dataclass(slots=True)
class DecodedFrame:
    """A frame's values. `values[name]` is None for a signal that is not usable (see `invalid`)."""

    name: str
    frame_id: int
    t: float
    values: dict
    invalid: dict = field(default_factory=dict)  # signal -> "not_available" | "out_of_range"
    problem: str | None = None                     # frame-level: "dlc" | "crc" | "decode_error"
    counter: int | None = None


@dataclass(slots=True)
class _SignalPlan:
    name: str
    start: int
    mask: int
    factor: float
    offset: float
    minimum: float | None
    maximum: float | None
    not_available: int | None
    keep_raw: bool  # counters, CRCs, enums: raw integer


class _MessagePlan:
    def __init__(self, message: cantools.database.can.Message):
        self.message = message
        self.name = message.name
        self.length = message.length
        self.data_id = e2e_data_id(message)
        self.has_counter = any(s.name == "Counter" for s in message.signals)
        simple = not message.is_multiplexed() and all(
            s.byte_order == "little_endian" and not s.is_signed and not s.is_float for s in message.signals
        )
        self.fast = simple
        self.signals: list[_SignalPlan] = []
        for s in message.signals:
            keep_raw = s.name in ("CRC", "Counter") or bool(s.choices) or (s.scale == 1 and s.offset == 0
                                                                             and s.length <= 4)
            na = (1 << s.length) - 1 if s.length in (8, 16) and not keep_raw else None
            self.signals.append(_SignalPlan(
                s.name, s.start, (1 << s.length) - 1, float(s.scale), float(s.offset),
                None if s.minimum is None else float(s.minimum),
                None if s.maximum is None else float(s.maximum), na, keep_raw))


class FastDecoder:
    """Decode frames of the DBC's messages; `decode` returns None for an id the DBC lacks."""

    def __init__(self, db: cantools.database.can.Database, names: set[str] | None = None):
        self.db = db
        self.plans: dict[tuple[int, bool], _MessagePlan] = {}
        for m in db.messages:
            if names is None or m.name in names:
                self.plans[(m.frame_id, m.is_extended_frame)] = _MessagePlan(m)

    def plan_for(self, frame_id: int, extended: bool) -> _MessagePlan | None:
        return self.plans.get((frame_id, extended))

    def decode(self, frame_id: int, extended: bool, data: bytes | bytearray, t: float) -> DecodedFrame | None:
        plan = self.plans.get((frame_id, extended))
        if plan is None:
            return None
        out = DecodedFrame(plan.name, frame_id, t, {})
        if len(data) != plan.length:
            out.problem = "dlc"
            return out
        if plan.data_id is not None:
            if not _crc_ok(data, plan.data_id):
                out.problem = "crc"
                out.counter = data[1] & 0x0F
                return out
            out.counter = data[1] & 0x0F
        if plan.fast:
            raw_all = int.from_bytes(data, "little")
            values = out.values
            for s in plan.signals:
                raw = (raw_all >> s.start) & s.mask
                if s.keep_raw:
                    values[s.name] = raw
                    continue
                if raw == s.not_available:
                    values[s.name] = None
                    out.invalid[s.name] = "not_available"
                    continue
                v = raw * s.factor + s.offset
                if (s.minimum is not None and v < s.minimum - 1e-9) or (s.maximum is not None and v > s.maximum + 1e-9):
                    values[s.name] = None
                    out.invalid[s.name] = "out_of_range"
                    continue
                values[s.name] = v
            return out
        try:
            decoded = plan.message.decode(bytes(data), decode_choices=False, scaling=True)
        except Exception:  # cantools raises several types on a payload that does not fit
            out.problem = "decode_error"
            return out
        out.values = {k: float(v) for k, v in decoded.items()}
        return out
