"""The ECU's frame schedule: APU_* frames on their DBC cycle times, DBC-encoded, E2E-protected.

Cycle times come from the DBC (GenMsgCycleTime): APU_EngineData1 10 ms, APU_EngineData2 20 ms,
APU_Control 50 ms, APU_Ambient 100 ms. Payloads are packed from the DBC's signal definitions
(values clipped to the signal's range first, then raw = round((value - offset) / scale) by the
signal's own cantools conversion, which is the quantisation; raw << start for a little-endian
unsigned signal), then the 4-bit rolling counter goes into byte 1 and byte 0 gets the AUTOSAR E2E
profile 2 CRC (CRC-8H2F: poly 0x2F, init 0xFF, final xor 0xFF, over bytes 1..n-1 then the DBC's
E2EDataId), computed here from a table built at import (independent of the gateway's own CRC
code). Both are the ECU's packing prepared once per message instead of cantools' generic
Message.encode and cantools.autosar.end_to_end.compute_profile2_crc per frame; tests check them
bit for bit against those two on many random and edge values. Each message's packing is generated
once as straight-line Python (_packer_source: the per-signal steps unrolled, the CRC from per-signal
tables by its linearity); `frame_function` gives the scenario one such call per frame, values as arguments.
"""

from __future__ import annotations

import functools
import inspect
from dataclasses import dataclass
from typing import Any, Callable

import can
import numpy as np
from cantools.database.conversion import IdentityConversion, LinearConversion

from gateway.contract import ECU_MESSAGES, cycle_time_s, e2e_data_id, load_database

TICK_S = 0.01   # the ECU's task period (the fastest frame), s

CRC8H2F_POLY = 0x2F


def _crc8h2f_table(poly: int = CRC8H2F_POLY) -> bytes:
    """t[i] = CRC register after shifting byte i through it MSB first (no reflection)."""
    table = bytearray(256)
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ poly) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table[i] = c
    return bytes(table)


CRC8H2F_TABLE = _crc8h2f_table()


def profile2_crc(payload: bytes | bytearray, data_id: int) -> int:
    """AUTOSAR E2E profile 2 CRC of payload: CRC-8H2F over payload[1:] followed by the byte data_id
    (crc = 0xFF; crc = T[crc ^ b] per byte; result crc ^ 0xFF)."""
    t = CRC8H2F_TABLE
    crc = 0xFF
    for b in payload[1:]:
        crc = t[crc ^ b]
    return t[crc ^ data_id] ^ 0xFF


# The CRC in the generated packers, by its linearity: over GF(2) the profile 2 CRC of a frame is
#     crc = K ^ L(byte 1) ^ ... ^ L(byte n-1),   K = profile2_crc(all-zero payload, data id)
# with L the zero-init, no-xorout CRC register's response to one byte at its position (the CRC-8H2F table
# is linear: T[a ^ b] = T[a] ^ T[b]). Summing L over the bytes a signal spans gives the signal's own table,
# crc = K ^ CNT[counter] ^ S_1[raw_1] ^ ... : a few lookups per frame instead of a step per byte.
@functools.lru_cache(maxsize=None)
def _crc_byte_responses(length: int) -> tuple[np.ndarray, ...]:
    """R[p][b] = the zero-init CRC register, over bytes 1..length-1 and then the data id, for a payload that
    is 0 but for byte b at position p (R[0] all 0: byte 0 is the CRC's own, outside the CRC). Run for the
    8 one-bit bytes at each position, the rest by linearity."""
    t = CRC8H2F_TABLE

    def run(p: int, b: int) -> int:
        crc = 0
        for q in range(1, length):
            crc = t[crc ^ (b if q == p else 0)]
        return t[crc]                 # the data id's step (its own part is in K)

    out = [np.zeros(256, np.uint8)]
    for p in range(1, length):
        bit = [run(p, 1 << k) for k in range(8)]
        resp = [0] * 256
        for b in range(1, 256):
            resp[b] = resp[b & (b - 1)] ^ bit[(b & -b).bit_length() - 1]
        out.append(np.array(resp, np.uint8))
    return tuple(out)


@functools.lru_cache(maxsize=None)
def _crc_signal_table(length: int, start: int, width: int) -> bytes:
    """S[raw] = the CRC's response to raw << start alone (bits in byte 0 do not count), raw < 2**width <= 2**16."""
    resp = _crc_byte_responses(length)
    raw = np.arange(1 << width, dtype=np.int64)
    acc = np.zeros(1 << width, np.uint8)
    for p in range(max(1, start // 8), min(length, (start + width - 1) // 8 + 1)):
        shift = start - 8 * p        # byte p of raw << start is (raw << shift) & 0xFF, or raw >> -shift
        acc ^= resp[p][((raw << shift) if shift >= 0 else (raw >> -shift)) & 0xFF]
    return acc.tobytes()


def _chunks(width: int) -> list[tuple[int, int]]:
    """(first bit, bits) of the <= 16-bit pieces a signal's CRC tables cover (2**16 entries at most each)."""
    return [(lo, min(16, width - lo)) for lo in range(0, width, 16)]


# can.Message's leading parameters, as the generated frame functions pass them positionally
# (keyword arguments cost more than the rest of its constructor); checked here so that a python-can that
# reorders them fails at import
_MESSAGE_ARGS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel",
                 "dlc", "data")
if tuple(inspect.signature(can.Message).parameters)[:len(_MESSAGE_ARGS)] != _MESSAGE_ARGS:
    raise ImportError(f"sim.ecu: can.Message's parameters no longer start {_MESSAGE_ARGS}")

# conversion kinds of a packed signal
_IDENTITY, _LINEAR, _OTHER = 0, 1, 2


@dataclass
class _Msg:
    name: str
    frame_id: int
    is_extended: bool
    length: int
    period_ticks: int
    offset_s: float
    data_id: int | None
    counter_shift: int
    # per data signal: (name, start bit, kind, scale, offset, to_raw, lo, hi, raw limit)
    fields: tuple
    ranges: dict[str, tuple[float, float]]
    counter: int = 0
    pack: Any = None      # pack(*values in fields order) -> bytearray, compiled by _compile_packer


def _field(m, s) -> tuple:
    if s.byte_order != "little_endian" or s.is_signed or s.is_float:
        raise ValueError(f"{m.name}.{s.name}: the bench ECU packs unsigned little-endian integer signals only")
    conv = s.conversion
    if type(conv) is IdentityConversion:
        kind = _IDENTITY
    elif type(conv) is LinearConversion and not conv.is_float:
        kind = _LINEAR
    else:
        kind = _OTHER
    lo = float(s.minimum if s.minimum is not None else -1e300)
    hi = float(s.maximum if s.maximum is not None else 1e300)
    return (s.name, s.start, kind, conv.scale, conv.offset, conv.numeric_scaled_to_raw, lo, hi, 1 << s.length)


def _unfit(m: _Msg, sig: str, raw) -> None:
    raise ValueError(f"{m.name}.{sig}: raw value {raw} does not fit the signal")


def _packer_source(m: _Msg, fn: str, lead: tuple[str, ...], ret: str, order: tuple[str, ...] | None = None) -> str:
    """Python source of one message's packing, unrolled: per data signal v_i (physical value, in fields order)
    clip to [lo_i, hi_i], raw_i by the signal's conversion, range check; then the word (counter and raws,
    the CRC byte 0) and its bytes with byte 0 = the E2E profile 2 CRC over bytes 1..n-1 and the data id,
    by the signals' CRC tables (see _crc_signal_table). Operation for operation what a generic loop over
    m.fields does, without its per-field tuple unpacking and kind dispatch (which cost most of a frame's
    encoding)."""
    vs = [f"v{i}" for i in range(len(m.fields))]
    if order is None:
        params = vs
    else:   # the values in `order` (signal names; a name the message lacks takes a value it ignores)
        index = {f[0]: i for i, f in enumerate(m.fields)}
        for f in m.fields:
            if f[0] not in order:
                raise KeyError(f[0])
        params = [vs[index[n]] if n in index else f"_ignored{j}" for j, n in enumerate(order)]
    lines = [f"def {fn}({', '.join(lead + tuple(params))}):"]
    word = [f"c << {m.counter_shift}"]
    for i, (sig, start, kind, _scale, _offset, _to_raw, _lo, _hi, _limit) in enumerate(m.fields):
        v = vs[i]
        lines.append(f"    {v} = lo{i} if {v} < lo{i} else (hi{i} if {v} > hi{i} else {v})")
        if kind == _IDENTITY:
            lines.append(f"    r{i} = round({v})")
        elif kind == _LINEAR and _offset == 0:   # v - 0 is v, bit for bit (-0.0 - 0.0 is -0.0): skip it
            lines.append(f"    r{i} = round({v} / scale{i})")
        elif kind == _LINEAR:
            lines.append(f"    r{i} = round(({v} - offset{i}) / scale{i})")
        else:
            lines.append(f"    r{i} = to_raw{i}({v})")
        lines.append(f"    if not 0 <= r{i} < limit{i}:")
        lines.append(f"        unfit(m, {sig!r}, r{i})")
        word.append(f"r{i} << {start}")
    lines.append("    c = m.counter")
    lines.append("    m.counter = (c + 1) & 0x0F")
    lines.append(f"    w = {' | '.join(word)}")
    if m.data_id is not None:
        crc = ["CRC_K", "CRC_CNT[c]"]
        for i, f in enumerate(m.fields):   # a table per 16 bits of a signal (see _compile)
            chunks = _chunks(f[8].bit_length() - 1)
            crc += ([f"CRC_S{i}_0[r{i}]"] if len(chunks) == 1 else
                    [f"CRC_S{i}_{j}[(r{i} >> {lo}) & 0x{(1 << n) - 1:X}]" for j, (lo, n) in enumerate(chunks)])
        # byte 0 is the CRC (the word's byte 0 is the CRC signal, 0 so far, unless a signal reaches into it)
        keep = " & ~0xFF" if (m.counter_shift < 8 or any(f[1] < 8 for f in m.fields)) else ""
        lines.append(f"    data = bytearray((w{keep} | ({' ^ '.join(crc)})).to_bytes({m.length}, 'little'))")
    else:
        lines.append(f"    data = bytearray(w.to_bytes({m.length}, 'little'))")
    lines.append(f"    return {ret}")
    return "\n".join(lines) + "\n"


def _compile(m: _Msg, fn: str, lead: tuple[str, ...], ret: str, order: tuple[str, ...] | None = None,
             **names: Any) -> Callable:
    ns: dict[str, Any] = {"m": m, "unfit": _unfit, "round": round, "bytearray": bytearray, **names}
    for i, (_sig, _start, _kind, scale, offset, to_raw, lo, hi, limit) in enumerate(m.fields):
        ns.update({f"lo{i}": lo, f"hi{i}": hi, f"scale{i}": scale, f"offset{i}": offset, f"to_raw{i}": to_raw,
                   f"limit{i}": limit})
    if m.data_id is not None:
        ns["CRC_K"] = profile2_crc(bytes(m.length), m.data_id)
        ns["CRC_CNT"] = _crc_signal_table(m.length, m.counter_shift, 4)   # the counter is & 0x0F
        for i, f in enumerate(m.fields):
            for j, (lo, n) in enumerate(_chunks(f[8].bit_length() - 1)):
                ns[f"CRC_S{i}_{j}"] = _crc_signal_table(m.length, f[1] + lo, n)
    src = _packer_source(m, fn, lead, ret, order)
    exec(_code(src, m.name), ns)   # noqa: S102 (our own generated source; _packer_source gives it to read)
    return ns[fn]


@functools.lru_cache(maxsize=256)
def _code(src: str, name: str):
    """The compiled packer source (compiled once per process: every scenario builds the same packers)."""
    return compile(src, f"<sim.ecu packer {name}>", "exec")


class EcuFrameEncoder:
    """Encodes the ECU's frames. `due(k)` -> names due at tick k; `frame_function(name)` -> f(t, *values) ->
    can.Message; `payload(name, values)` -> the data bytes of one frame."""

    def __init__(self, dbc_path=None, channel: str | None = None) -> None:
        db = load_database(dbc_path)
        self.channel = channel
        self.msgs: dict[str, _Msg] = {}
        for i, name in enumerate(ECU_MESSAGES):
            m = db.get_message_by_name(name)
            period = cycle_time_s(m) or TICK_S
            sigs = {s.name: s for s in m.signals}
            if "CRC" not in sigs or "Counter" not in sigs:
                raise ValueError(f"{name}: the bench ECU needs its CRC and Counter signals")
            fields = tuple(_field(m, s) for s in m.signals if s.name not in ("CRC", "Counter"))
            data_id = e2e_data_id(m)
            if data_id is not None and not (0 <= data_id <= 0xFF and m.length >= 2):
                raise ValueError(f"{name}: E2EDataId {data_id} is not a byte, or the frame is shorter than 2 bytes")
            _field(m, sigs["Counter"])   # same packing checks as the data signals
            # frames of one tick go out 1 ms apart in id order, as an ECU's CAN driver queues them
            self.msgs[name] = _Msg(name, m.frame_id, m.is_extended_frame, m.length, max(1, round(period / TICK_S)),
                                   i * 0.001, data_id, sigs["Counter"].start, fields,
                                   {f[0]: (f[6], f[7]) for f in fields})
            msg = self.msgs[name]
            msg.pack = _compile(msg, "pack", (), "data")
        self.names = tuple(self.msgs)

    def due(self, k: int) -> list[str]:
        return [n for n, m in self.msgs.items() if k % m.period_ticks == 0]

    def payload(self, name: str, values: dict[str, float]) -> bytes:
        """The frame's data bytes for physical `values` (every data signal of the message)."""
        m = self.msgs[name]
        return bytes(m.pack(*[values[f[0]] for f in m.fields]))

    def frame_function(self, name: str, order: tuple[str, ...] | None = None) -> Callable[..., can.Message]:
        """f(t, *values) -> the frame of message `name` at time t, on the encoder's channel as of now, for the
        values of the signals named in `order` (default: its data signals in packing order;
        names it lacks take values it ignores, as payload() ignores extra keys; KeyError for a data signal
        not in `order`). The per-frame path of a scenario (one call, no dict of values): the same data as
        payload(), advancing the same counter."""
        m = self.msgs[name]
        return _compile(m, "frame", ("t",), "Message(t, frame_id, is_extended, False, False, channel, None, data)",
                        order, Message=can.Message, frame_id=m.frame_id, is_extended=m.is_extended,
                        channel=self.channel)
