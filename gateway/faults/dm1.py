"""J1939-73 DM1 (active diagnostic trouble codes, PGN 65226) payloads and J1939-21 BAM transport.

DM1 payload::

    byte 0  lamp status:  bits 7-6 MIL, 5-4 red stop, 3-2 amber warning, 1-0 protect (00 off, 01 on)
    byte 1  lamp flash:   same layout (11 = no flash / not available)
    then 4 bytes per DTC (conversion method 4, CM = 0):
        SPN bits 0-7, SPN bits 8-15, [SPN bits 16-18 << 5 | FMI], [CM << 7 | OC (7 bit)]
    no active DTC: lamps off, one all-zero DTC (SPN 0, FMI 0, OC 0), bytes 6-7 = 0xFF

One DTC fits a single 8-byte frame (padded with 0xFF). More than one DTC makes a payload of
2 + 4 n bytes, sent by BAM: one TP.CM_BAM frame (control byte 32, total size, packet count,
0xFF, PGN of the carried message, 3 bytes little endian) and then TP.DT frames (sequence
number 1..n, 7 data bytes each, the last padded with 0xFF).
"""

from __future__ import annotations

from dataclasses import dataclass

from gateway.faults.catalogue import LAMPS

PGN_DM1 = 65226
PGN_TP_CM = 0xEC00
PGN_TP_DT = 0xEB00
BAM_CONTROL = 32
SOURCE_ADDRESS = 0x80
DM1_ID = (6 << 26) | (PGN_DM1 << 8) | SOURCE_ADDRESS                 # 0x18FECA80
TP_CM_BAM_ID = (7 << 26) | ((PGN_TP_CM | 0xFF) << 8) | SOURCE_ADDRESS  # 0x1CECFF80 (to global)
TP_DT_ID = (7 << 26) | ((PGN_TP_DT | 0xFF) << 8) | SOURCE_ADDRESS      # 0x1CEBFF80
_LAMP_SHIFT = {"protect": 0, "amber_warning": 2, "red_stop": 4, "malfunction": 6}


@dataclass(frozen=True)
class Dtc:
    spn: int
    fmi: int
    oc: int = 1


@dataclass(frozen=True)
class Dm1:
    lamps: dict
    dtcs: tuple


def lamp_byte(lamps_on: set[str] | frozenset) -> int:
    """Lamp status byte: 01 for each lamp in lamps_on, 00 otherwise."""
    b = 0
    for name in lamps_on:
        if name not in _LAMP_SHIFT:
            raise ValueError(f"unknown lamp {name!r} (one of {LAMPS})")
        b |= 1 << _LAMP_SHIFT[name]
    return b


def encode_dtc(d: Dtc) -> bytes:
    if not 0 <= d.spn < (1 << 19):
        raise ValueError(f"SPN {d.spn} does not fit 19 bits")
    if not 0 <= d.fmi < 32:
        raise ValueError(f"FMI {d.fmi} does not fit 5 bits")
    oc = min(max(int(d.oc), 0), 126)   # 127 = not available
    return bytes((d.spn & 0xFF, (d.spn >> 8) & 0xFF, ((d.spn >> 16) & 0x07) << 5 | d.fmi, oc & 0x7F))


def dm1_payload(dtcs: list[Dtc], lamps_on: set[str]) -> bytes:
    """The DM1 payload (2 + 4 n bytes; at least 8 bytes, padded with 0xFF)."""
    if not dtcs:
        return bytes((0x00, 0xFF, 0, 0, 0, 0, 0xFF, 0xFF))
    body = bytes((lamp_byte(lamps_on), 0xFF)) + b"".join(encode_dtc(d) for d in dtcs)
    return body + b"\xFF" * (8 - len(body)) if len(body) < 8 else body


def bam_frames(payload: bytes, pgn: int = PGN_DM1) -> list[tuple[int, bytes]]:
    """(arbitration id, 8 data bytes) of TP.CM_BAM and the TP.DT frames carrying payload."""
    if not 9 <= len(payload) <= 1785:
        raise ValueError(f"BAM carries 9..1785 bytes, not {len(payload)}")
    n = (len(payload) + 6) // 7
    cm = bytes((BAM_CONTROL, len(payload) & 0xFF, len(payload) >> 8, n, 0xFF,
                pgn & 0xFF, (pgn >> 8) & 0xFF, (pgn >> 16) & 0xFF))
    frames = [(TP_CM_BAM_ID, cm)]
    for i in range(n):
        chunk = payload[7 * i: 7 * i + 7]
        frames.append((TP_DT_ID, bytes((i + 1,)) + chunk + b"\xFF" * (7 - len(chunk))))
    return frames


def dm1_frames(dtcs: list[Dtc], lamps_on: set[str]) -> list[tuple[int, bytes]]:
    """The frames that carry this DM1: one DM1 frame for 0 or 1 DTC, BAM for more."""
    payload = dm1_payload(dtcs, lamps_on)
    if len(dtcs) <= 1:
        return [(DM1_ID, payload)]
    return bam_frames(payload)


def parse_dm1(payload: bytes) -> Dm1:
    """Inverse of dm1_payload: lamps {name: 0..3} and the DTCs (the all-zero one dropped)."""
    if len(payload) < 6:
        raise ValueError(f"DM1 payload of {len(payload)} bytes is too short (at least 6)")
    lamps = {name: (payload[0] >> sh) & 0x3 for name, sh in _LAMP_SHIFT.items()}
    dtcs = []
    for i in range(2, len(payload) - 3, 4):
        b = payload[i: i + 4]
        spn = b[0] | b[1] << 8 | (b[2] >> 5) << 16
        fmi = b[2] & 0x1F
        oc = b[3] & 0x7F
        if spn == 0 and fmi == 0:
            continue
        if b == b"\xFF\xFF\xFF\xFF":
            continue
        dtcs.append(Dtc(spn, fmi, oc))
    return Dm1(lamps, tuple(dtcs))


class BamReassembler:
    """Collects TP.CM_BAM + TP.DT frames of one source into the carried payload."""

    def __init__(self):
        self._size = 0
        self._packets = 0
        self._pgn = None
        self._data: dict[int, bytes] = {}

    def feed(self, arbitration_id: int, data: bytes) -> tuple[int, bytes] | None:
        """Feed one frame; returns (pgn, payload) when a BAM message is complete."""
        pf = (arbitration_id >> 16) & 0xFF
        if pf == 0xEC and data[0] == BAM_CONTROL:
            self._size = data[1] | data[2] << 8
            self._packets = data[3]
            self._pgn = data[5] | data[6] << 8 | data[7] << 16
            self._data = {}
            return None
        if pf == 0xEB and self._pgn is not None:
            self._data[data[0]] = bytes(data[1:8])
            if len(self._data) == self._packets:
                payload = b"".join(self._data[i] for i in range(1, self._packets + 1))[: self._size]
                pgn, self._pgn = self._pgn, None
                return pgn, payload
        return None
