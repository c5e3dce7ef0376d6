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
bit for bit against those two on many random and edge values.
"""

from __future__ import annotations

from dataclasses import dataclass

import can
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


class EcuFrameEncoder:
    """Encodes the ECU's frames. `due(k)` -> names due at tick k; `frame(name, t, values)` -> can.Message."""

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
        self.names = tuple(self.msgs)

    def due(self, k: int) -> list[str]:
        return [n for n, m in self.msgs.items() if k % m.period_ticks == 0]

    def payload(self, name: str, values: dict[str, float]) -> bytes:
        """The frame's data bytes for physical `values` (every data signal of the message)."""
        return bytes(self._payload(self.msgs[name], values))

    def _payload(self, m: _Msg, values: dict[str, float]) -> bytearray:
        word = m.counter << m.counter_shift      # the CRC signal is 0 until the CRC is written
        for sig, start, kind, scale, offset, to_raw, lo, hi, limit in m.fields:
            v = values[sig]
            v = lo if v < lo else (hi if v > hi else v)
            if kind == _IDENTITY:
                raw = round(v)
            elif kind == _LINEAR:
                raw = round((v - offset) / scale)
            else:
                raw = to_raw(v)
            if not 0 <= raw < limit:
                raise ValueError(f"{m.name}.{sig}: raw value {raw} does not fit the signal")
            word |= raw << start
        m.counter = (m.counter + 1) & 0x0F
        data = bytearray(word.to_bytes(m.length, "little"))
        if m.data_id is not None:
            data[0] = profile2_crc(data, m.data_id)
        return data

    def frame(self, name: str, t: float, values: dict[str, float]) -> can.Message:
        m = self.msgs[name]
        # a bytearray: can.Message keeps it as its data instead of copying
        return can.Message(timestamp=t, arbitration_id=m.frame_id, is_extended_id=m.is_extended,
                           data=self._payload(m, values), channel=self.channel)
