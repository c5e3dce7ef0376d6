"""AUTOSAR E2E profile 2 as the DBC lays it out.

Byte 0 is CRC-8H2F (polynomial 0x2F, initial value 0xFF, final XOR 0xFF, not
reflected) over bytes 1..n-1 followed by the message's 8-bit data id; the low
nibble of byte 1 is a 4-bit rolling counter. This is the CRC cantools computes in
`cantools.autosar.end_to_end.compute_profile2_crc(payload, data_id)`; ours is a
table lookup because it runs on every frame (tests check the two agree).
"""

from __future__ import annotations


def _table() -> bytes:
    t = bytearray(256)
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ 0x2F) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        t[i] = c
    return bytes(t)


CRC8H2F_TABLE = _table()
# Two bytes per lookup: TABLE2[(crc ^ a) << 8 | b] = TABLE[TABLE[crc ^ a] ^ b]. An 8-byte frame's CRC
# (bytes 1..7 and the data id) is then four lookups instead of eight.
CRC8H2F_TABLE2 = bytes(CRC8H2F_TABLE[CRC8H2F_TABLE[i >> 8] ^ (i & 0xFF)] for i in range(65536))


def crc8h2f(data: bytes | bytearray | memoryview, data_id: int) -> int:
    """CRC-8H2F of `data` followed by the byte `data_id`."""
    t = CRC8H2F_TABLE
    crc = 0xFF
    for b in data:
        crc = t[crc ^ b]
    crc = t[crc ^ (data_id & 0xFF)]
    return crc ^ 0xFF


def _crc8h2f_of_frame8(payload: bytes | bytearray, data_id: int) -> int:
    """crc8h2f(payload[1:8], data_id) of an 8-byte frame: unrolled, two bytes per lookup."""
    t2 = CRC8H2F_TABLE2
    c = t2[((0xFF ^ payload[1]) << 8) | payload[2]]
    c = t2[((c ^ payload[3]) << 8) | payload[4]]
    c = t2[((c ^ payload[5]) << 8) | payload[6]]
    c = t2[((c ^ payload[7]) << 8) | (data_id & 0xFF)]
    return c ^ 0xFF


def protect(payload: bytearray, data_id: int, counter: int) -> bytearray:
    """Write counter (mod 16) into byte 1's low nibble and the CRC into byte 0, in place."""
    payload[1] = (payload[1] & 0xF0) | (counter & 0x0F)
    if len(payload) == 8:
        payload[0] = _crc8h2f_of_frame8(payload, data_id)
    else:
        payload[0] = crc8h2f(memoryview(payload)[1:], data_id)
    return payload


def crc_ok(payload: bytes | bytearray, data_id: int) -> bool:
    if len(payload) == 8:  # the DBC's frames
        return payload[0] == _crc8h2f_of_frame8(payload, data_id)
    return len(payload) >= 2 and payload[0] == crc8h2f(memoryview(payload)[1:], data_id)


def counter_of(payload: bytes | bytearray) -> int:
    return payload[1] & 0x0F


def counter_gap(previous: int, current: int) -> int:
    """Frames lost between two counters (mod 16): 0 in sequence, -1 repeated, else the count skipped.

    A jump of 15 is read as 'repeated or out of order' would be ambiguous with 14
    lost frames; at the DBC's cycle times 14 consecutive losses are a COMM_FAULT
    anyway, so 15 counts as out of order (-2).
    """
    d = (current - previous) & 0x0F
    if d == 1:
        return 0
    if d == 0:
        return -1
    if d == 15:
        return -2
    return d - 1


class CounterMonitor:
    """Rolling counter history per message: tells lost, repeated and out-of-order frames apart.

    `check(name, counter)` returns None when in sequence (or the first frame), else
    one of "counter_lost", "counter_repeat", "counter_order", and tracks how many
    consecutive repeats a message has shown (a stuck counter means a frozen ECU).
    """

    def __init__(self) -> None:
        self.last: dict[str, int] = {}
        self.lost: dict[str, int] = {}
        self.repeats: dict[str, int] = {}

    def check(self, name: str, counter: int) -> str | None:
        last = self.last
        prev = last.get(name)
        last[name] = counter
        if prev is None:
            return None
        # counter_gap(prev, counter), inlined for the common case (every received frame): in sequence
        d = (counter - prev) & 0x0F
        if d == 1:
            self.repeats[name] = 0
            return None
        gap = counter_gap(prev, counter)
        if gap == -1:
            self.repeats[name] = self.repeats.get(name, 0) + 1
            return "counter_repeat"
        self.repeats[name] = 0
        if gap == -2:
            return "counter_order"
        self.lost[name] = self.lost.get(name, 0) + gap
        return "counter_lost"

    def stuck(self, name: str, limit: int) -> bool:
        return self.repeats.get(name, 0) >= limit
