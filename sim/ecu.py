"""The ECU's frame schedule: APU_* frames on their DBC cycle times, DBC-encoded, E2E-protected.

Cycle times come from the DBC (GenMsgCycleTime): APU_EngineData1 10 ms, APU_EngineData2 20 ms,
APU_Control 50 ms, APU_Ambient 100 ms. Payloads are encoded with cantools on the DBC (values clipped to
the signal's range first; cantools rounds to the raw scaling, which is the quantisation), then the 4-bit
rolling counter goes into byte 1 and byte 0 gets the AUTOSAR E2E profile 2 CRC computed by
cantools.autosar.end_to_end.compute_profile2_crc(payload, data_id), data_id from the DBC's E2EDataId
(independent of the gateway's own CRC code).
"""

from __future__ import annotations

from dataclasses import dataclass

import can
from cantools.autosar.end_to_end import compute_profile2_crc

from gateway.contract import ECU_MESSAGES, cycle_time_s, e2e_data_id, load_database

TICK_S = 0.01   # the ECU's task period (the fastest frame), s


@dataclass
class _Msg:
    name: str
    frame_id: int
    is_extended: bool
    period_ticks: int
    offset_s: float
    data_id: int | None
    encode: object
    ranges: dict[str, tuple[float, float]]
    counter: int = 0


class EcuFrameEncoder:
    """Encodes the ECU's frames. `due(k)` -> names due at tick k; `frame(name, t, values)` -> can.Message."""

    def __init__(self, dbc_path=None, channel: str | None = None) -> None:
        db = load_database(dbc_path)
        self.channel = channel
        self.msgs: dict[str, _Msg] = {}
        for i, name in enumerate(ECU_MESSAGES):
            m = db.get_message_by_name(name)
            period = cycle_time_s(m) or TICK_S
            ranges = {s.name: (float(s.minimum if s.minimum is not None else -1e300),
                               float(s.maximum if s.maximum is not None else 1e300)) for s in m.signals}
            # frames of one tick go out 1 ms apart in id order, as an ECU's CAN driver queues them
            self.msgs[name] = _Msg(name, m.frame_id, m.is_extended_frame, max(1, round(period / TICK_S)),
                                   i * 0.001, e2e_data_id(m), m.encode, ranges)
        self.names = tuple(self.msgs)

    def due(self, k: int) -> list[str]:
        return [n for n, m in self.msgs.items() if k % m.period_ticks == 0]

    def payload(self, name: str, values: dict[str, float]) -> bytes:
        m = self.msgs[name]
        vals = {"CRC": 0, "Counter": m.counter}
        for sig, v in values.items():
            lo, hi = m.ranges[sig]
            vals[sig] = lo if v < lo else (hi if v > hi else v)
        data = bytearray(m.encode(vals, scaling=True, padding=False, strict=False))
        m.counter = (m.counter + 1) & 0x0F
        if m.data_id is not None:
            data[0] = compute_profile2_crc(bytes(data), m.data_id)
        return bytes(data)

    def frame(self, name: str, t: float, values: dict[str, float]) -> can.Message:
        m = self.msgs[name]
        return can.Message(timestamp=t, arbitration_id=m.frame_id, is_extended_id=m.is_extended,
                           data=self.payload(name, values), channel=self.channel)
