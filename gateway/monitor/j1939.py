"""J1939 pieces a bus monitor needs: PGN of an id, BAM reassembly (J1939-21), DM1 DTCs (J1939-73).

Written for the monitor from the standards, not shared with the gateway's encoder
(`gateway.faults.dm1`), so that the monitor checks the gateway instead of agreeing with it.

29-bit id: priority (3) | EDP/DP (2) | PF (8) | PS (8) | SA (8). PGN = EDP/DP|PF|PS when
PF >= 240 (PDU2, broadcast), EDP/DP|PF|00 when PF < 240 (PDU1: PS is the destination).

DM1 payload: byte 0 lamp status (bits 1-0 protect, 3-2 amber warning, 5-4 red stop, 7-6
malfunction; 00 off, 01 on, 11 not available), byte 1 lamp flash, then 4 bytes per DTC in
conversion method 4 (CM bit = 0):

    SPN bits 0-7 | SPN bits 8-15 | SPN bits 16-18 << 5 | FMI (5 bits) | CM << 7 | OC (7 bits)

i.e. SPN = DTC_SPN_Low + (DTC_SPN_High << 16) in the DBC's DM1 signals. A DM1 with no
active code carries one all-zero DTC (SPN 0, FMI 0).

BAM: TP.CM (PF 0xEC) with control byte 32, total size (2 bytes LE), packet count, 0xFF, PGN
(3 bytes LE); then TP.DT (PF 0xEB) frames: sequence number 1..n and 7 data bytes. J1939-21
allows 50-200 ms between packets; a gap over T1 = 750 ms abandons the message.
"""

from __future__ import annotations

from dataclasses import dataclass

PGN_DM1 = 65226
PGN_DM2 = 65227   # previously active codes: the DM1 layout
PF_TP_CM = 0xEC
PF_TP_DT = 0xEB
BAM_CONTROL = 32
T1_S = 0.75
LAMP_SHIFTS = (("protect", 0), ("amber_warning", 2), ("red_stop", 4), ("malfunction", 6))


def pgn_of(arbitration_id: int) -> int:
    """The parameter group number of a 29-bit J1939 id."""
    pf = (arbitration_id >> 16) & 0xFF
    pgn = (arbitration_id >> 8) & 0x3FFFF
    return pgn & 0x3FF00 if pf < 240 else pgn


def source_address(arbitration_id: int) -> int:
    return arbitration_id & 0xFF


@dataclass(frozen=True)
class Dtc:
    """One diagnostic trouble code: SPN (19 bit), FMI (5 bit), occurrence count (7 bit)."""

    spn: int
    fmi: int
    oc: int
    cm: int = 0


def parse_dtc(b: bytes) -> Dtc:
    """4 bytes, conversion method 4 -> Dtc."""
    return Dtc(spn=b[0] | (b[1] << 8) | ((b[2] >> 5) << 16), fmi=b[2] & 0x1F, oc=b[3] & 0x7F, cm=b[3] >> 7)


def parse_lamps(byte0: int) -> dict[str, int]:
    """Lamp status byte -> {lamp: 0 off, 1 on, 2 reserved, 3 not available}."""
    return {name: (byte0 >> sh) & 0x3 for name, sh in LAMP_SHIFTS}


def is_placeholder(d: Dtc) -> bool:
    """The 'no active DTC' entry (all zero), or padding / not-available bytes."""
    return (d.spn == 0 and d.fmi == 0) or (d.spn == 0x7FFFF and d.fmi == 0x1F)


def parse_dm1(payload: bytes) -> tuple[dict[str, int], list[Dtc]]:
    """DM1 payload (single frame or reassembled BAM) -> (lamps, active DTCs without placeholders)."""
    if len(payload) < 6:
        raise ValueError(f"DM1 payload of {len(payload)} bytes: at least 6 (2 lamp bytes + one DTC)")
    dtcs = []
    for i in range(2, len(payload) - 3, 4):
        d = parse_dtc(payload[i:i + 4])
        if not is_placeholder(d):
            dtcs.append(d)
    return parse_lamps(payload[0]), dtcs


class BamAssembler:
    """Reassembles J1939-21 BAM transfers, one per source address.

    feed(t, id, data) returns (source address, pgn, payload) when a transfer completes, else None;
    problems (kind strings: bam_sequence, bam_timeout, bam_aborted, bam_orphan, bam_malformed)
    are appended to `self.problems` for the caller to count.
    """

    def __init__(self, timeout_s: float = T1_S) -> None:
        self.timeout_s = timeout_s
        self._open: dict[int, dict] = {}
        self.problems: list[str] = []

    def feed(self, t: float, arbitration_id: int, data: bytes) -> tuple[int, int, bytes] | None:
        pf = (arbitration_id >> 16) & 0xFF
        sa = arbitration_id & 0xFF
        if pf == PF_TP_CM:
            if len(data) < 8 or data[0] != BAM_CONTROL:
                return None  # RTS/CTS/abort are for a peer-to-peer session: not a monitor's business
            size = data[1] | (data[2] << 8)
            packets = data[3]
            if not (9 <= size <= 1785) or packets != (size + 6) // 7:
                self.problems.append("bam_malformed")
                self._open.pop(sa, None)
                return None
            if sa in self._open:
                self.problems.append("bam_aborted")  # a new announce before the last one finished
            self._open[sa] = {"size": size, "packets": packets, "pgn": data[5] | (data[6] << 8) | (data[7] << 16),
                              "next": 1, "buf": bytearray(), "t": t}
            return None
        if pf != PF_TP_DT or not data:
            return None
        cur = self._open.get(sa)
        if cur is None:
            self.problems.append("bam_orphan")
            return None
        if t - cur["t"] > self.timeout_s:
            self.problems.append("bam_timeout")
            del self._open[sa]
            return None
        if data[0] != cur["next"]:
            self.problems.append("bam_sequence")
            del self._open[sa]
            return None
        cur["buf"] += bytes(data[1:8])
        cur["next"] += 1
        cur["t"] = t
        if cur["next"] > cur["packets"]:
            del self._open[sa]
            return sa, cur["pgn"], bytes(cur["buf"][:cur["size"]])
        return None


__all__ = ["PGN_DM1", "PGN_DM2", "pgn_of", "source_address", "Dtc", "parse_dtc", "parse_lamps", "parse_dm1",
           "is_placeholder", "BamAssembler"]
