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

import functools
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
        self.unpack = self._compile() if self.fast else None

    def _compile(self):
        """One straight-line function per message: shifts, masks, scaling and range checks as constants.

        Generated from the DBC's numbers only (names go in as repr'd string literals), so no text
        from the DBC is executed as code.
        """
        lines = ["def unpack(w, values, invalid):"]
        for s in self.signals:
            key = repr(s.name)
            shifted = f"(w >> {int(s.start)})" if s.start else "w"
            lines.append(f"    r = {shifted} & {int(s.mask)}")
            if s.keep_raw:
                lines.append(f"    values[{key}] = r")
                continue
            if s.not_available is not None:
                lines.append(f"    if r == {int(s.not_available)}:")
                lines.append(f"        values[{key}] = None; invalid[{key}] = 'not_available'")
                lines.append("    else:")
                ind = "        "
            else:
                ind = "    "
            # r is >= 0, so with a positive factor r * factor is >= +0.0: adding an offset of 0 changes
            # nothing, and v >= offset, so the minimum test cannot fail where the offset meets it
            positive = s.factor > 0
            if positive and s.offset == 0.0:
                lines.append(f"{ind}v = r * {s.factor!r}")
            else:
                lines.append(f"{ind}v = r * {s.factor!r} + {s.offset!r}")
            conds = []
            if s.minimum is not None and not (positive and s.offset >= s.minimum - 1e-9):
                conds.append(f"v < {s.minimum - 1e-9!r}")
            if s.maximum is not None:
                conds.append(f"v > {s.maximum + 1e-9!r}")
            if conds:
                lines.append(f"{ind}if {' or '.join(conds)}:")
                lines.append(f"{ind}    values[{key}] = None; invalid[{key}] = 'out_of_range'")
                lines.append(f"{ind}else:")
                lines.append(f"{ind}    values[{key}] = v")
            else:
                lines.append(f"{ind}values[{key}] = v")
        namespace: dict = {}
        exec(_code("\n".join(lines), self.name), {}, namespace)  # noqa: S102
        return namespace["unpack"]


@functools.lru_cache(maxsize=256)
def _code(src: str, name: str):
    """The compiled unpacker source (compiled once per process: every pipeline of a DBC builds the same)."""
    return compile(src, f"<decode {name}>", "exec")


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
        fields = self.decode_fields((frame_id, extended), data)
        if fields is None:
            return None
        name, values, invalid, problem, counter = fields
        return DecodedFrame(name, frame_id, t, values, invalid, problem, counter)

    def decode_fields(self, key: tuple[int, bool], data: bytes | bytearray) -> tuple | None:
        """`decode` without the DecodedFrame, for the pipeline's per-frame path (a tuple costs a
        third of the dataclass): (name, values, invalid, problem, counter) of the frame whose
        (frame id, extended) is `key`, None for an id the DBC lacks."""
        plan = self.plans.get(key)
        if plan is None:
            return None
        if len(data) != plan.length:
            return plan.name, {}, {}, "dlc", None
        counter = None
        if plan.data_id is not None:
            if not _crc_ok(data, plan.data_id):
                return plan.name, {}, {}, "crc", data[1] & 0x0F
            counter = data[1] & 0x0F
        if plan.fast:  # the common case: one call of the message's straight-line unpacker
            values: dict = {}
            invalid: dict = {}
            plan.unpack(int.from_bytes(data, "little"), values, invalid)
            return plan.name, values, invalid, None, counter
        try:
            decoded = plan.message.decode(bytes(data), decode_choices=False, scaling=True)
        except Exception:  # cantools raises several types on a payload that does not fit
            return plan.name, {}, {}, "decode_error", counter
        return plan.name, {k: float(v) for k, v in decoded.items()}, {}, None, counter
