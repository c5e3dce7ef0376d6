"""J1939-21 pieces the maintenance node speaks: ids, Request, Acknowledgment, connection-mode transport.

29-bit id: priority (3) | EDP/DP (2) | PF (8) | PS (8) | SA (8). PF < 240 (PDU1): PS is the destination
address (0xFF global); PF >= 240 (PDU2): broadcast, PS is part of the PGN.

- Request (PGN 59904, PF 0xEA): 3 data bytes, the requested PGN little endian. A global request (DA
  0xFF) is answered to global and never NACKed; a destination-specific one for a PGN not served gets a
  NACK.
- Acknowledgment (PGN 59392, PF 0xE8): control byte (0 ACK, 1 NACK, 2 access denied, 3 cannot respond),
  group function 0xFF, 0xFF 0xFF, the address acknowledged (the requester), the PGN (3 bytes LE). Sent to
  global, as J1939-21 (2006 and later) says; byte 4 names the requester.
- Transport (TP.CM PF 0xEC, TP.DT PF 0xEB), payloads of 9..1785 bytes in packets of 7:
  BAM to global (see gateway.faults.dm1.bam_frames); to one address, RTS/CTS:

      originator  TP.CM_RTS (16, size LE, packets, max packets per CTS 0xFF, PGN)
      responder   TP.CM_CTS (17, packets it can take now (0 = hold), next packet number, 0xFF 0xFF, PGN)
      originator  TP.DT (sequence number, 7 bytes) for the packets the CTS asked for, then waits again
      responder   TP.CM_EndOfMsgAck (19, size LE, packets, 0xFF, PGN) after the last packet
      either      TP.CM_Conn_Abort (255, reason, 0xFF 0xFF 0xFF, PGN)

  Timeouts (J1939-21 5.10.2.4): T3 = 1.25 s, the originator waiting for a CTS or the EndOfMsgAck; T4 =
  1.05 s, waiting for the next CTS after a hold. On a timeout the originator sends Conn_Abort (reason 3).
  Time is the frames' time (the caller's `t`): no clock is read here.
"""

from __future__ import annotations

from dataclasses import dataclass

GATEWAY_ADDRESS = 0x80
GLOBAL = 0xFF
PGN_REQUEST = 59904       # 0xEA00
PGN_ACK = 59392           # 0xE800
PGN_TP_CM = 0xEC00
PGN_TP_DT = 0xEB00
PF_REQUEST, PF_ACK, PF_TP_CM, PF_TP_DT = 0xEA, 0xE8, 0xEC, 0xEB
ACK, NACK, ACCESS_DENIED, CANNOT_RESPOND = 0, 1, 2, 3
RTS, CTS, END_OF_MSG_ACK, BAM, ABORT = 16, 17, 19, 32, 255
ABORT_BUSY, ABORT_TIMEOUT = 1, 3
T3_S = 1.25
T4_S = 1.05
MAX_TP_SIZE = 1785


def j1939_id(pgn: int, sa: int = GATEWAY_ADDRESS, da: int = GLOBAL, priority: int = 6) -> int:
    """The 29-bit id of `pgn` from `sa`; for a PDU1 PGN (PF < 240) the destination `da` goes in PS."""
    pf = (pgn >> 8) & 0xFF
    if pf < 240:
        pgn = (pgn & 0x3FF00) | (da & 0xFF)
    return ((priority & 7) << 26) | ((pgn & 0x3FFFF) << 8) | (sa & 0xFF)


def pf_of(arbitration_id: int) -> int:
    return (arbitration_id >> 16) & 0xFF


def destination_of(arbitration_id: int) -> int:
    """PS of a PDU1 id (the destination address); GLOBAL for a PDU2 (broadcast) id."""
    return (arbitration_id >> 8) & 0xFF if pf_of(arbitration_id) < 240 else GLOBAL


def pgn_of(arbitration_id: int) -> int:
    pgn = (arbitration_id >> 8) & 0x3FFFF
    return pgn & 0x3FF00 if pf_of(arbitration_id) < 240 else pgn


def pgn_bytes(pgn: int) -> bytes:
    return bytes((pgn & 0xFF, (pgn >> 8) & 0xFF, (pgn >> 16) & 0xFF))


def pgn_from(data: bytes) -> int:
    return data[0] | data[1] << 8 | data[2] << 16


def acknowledgment(control: int, pgn: int, requester: int) -> tuple[int, bytes]:
    """(id, data) of an Acknowledgment (PGN 59392) from the gateway to global about `pgn`."""
    return j1939_id(PGN_ACK, da=GLOBAL), bytes((control, 0xFF, 0xFF, 0xFF, requester & 0xFF)) + pgn_bytes(pgn)


def packets(payload: bytes) -> list[bytes]:
    """The TP.DT data of `payload`: sequence number 1..n, 7 bytes each, the last padded with 0xFF."""
    out = []
    for i in range((len(payload) + 6) // 7):
        chunk = payload[7 * i: 7 * i + 7]
        out.append(bytes((i + 1,)) + chunk + b"\xFF" * (7 - len(chunk)))
    return out


def abort_frame(pgn: int, da: int, reason: int) -> tuple[int, bytes]:
    return j1939_id(PGN_TP_CM, da=da, priority=7), bytes((ABORT, reason, 0xFF, 0xFF, 0xFF)) + pgn_bytes(pgn)


@dataclass
class TransferEnd:
    """How an RTS/CTS transfer ended: "done" (EndOfMsgAck), "timeout" or "aborted" by the peer."""

    da: int
    pgn: int
    outcome: str
    reason: int | None = None


class RtsCtsSender:
    """One connection-mode transfer from the gateway to `da` (J1939-21 RTS/CTS, originator side).

    `start(t)` gives the RTS; `on_cm(t, data)` takes a TP.CM from the peer (CTS, EndOfMsgAck, Abort) and
    gives the frames to send; `poll(t)` gives the abort of a timed-out transfer. `end` is set when the
    transfer is over (then the caller drops it).
    """

    def __init__(self, da: int, pgn: int, payload: bytes):
        if not 9 <= len(payload) <= MAX_TP_SIZE:
            raise ValueError(f"RTS/CTS carries 9..{MAX_TP_SIZE} bytes, not {len(payload)}")
        self.da, self.pgn, self.payload = da, pgn, payload
        self.packets = packets(payload)
        self.deadline = 0.0
        self.end: TransferEnd | None = None
        self._cm_id = j1939_id(PGN_TP_CM, da=da, priority=7)
        self._dt_id = j1939_id(PGN_TP_DT, da=da, priority=7)

    def start(self, t: float) -> list[tuple[int, bytes]]:
        n = len(self.payload)
        self.deadline = t + T3_S
        return [(self._cm_id, bytes((RTS, n & 0xFF, n >> 8, len(self.packets), 0xFF)) + pgn_bytes(self.pgn))]

    def on_cm(self, t: float, data: bytes) -> list[tuple[int, bytes]]:
        if len(data) < 8 or pgn_from(data[5:8]) != self.pgn:
            return []                                  # about another transfer
        control = data[0]
        if control == CTS:
            count, first = data[1], data[2]
            if count == 0:                             # hold the connection open
                self.deadline = t + T4_S
                return []
            if not 1 <= first <= len(self.packets):
                return self._abort(t, 5)               # 5: bad sequence number (J1939-21 abort reasons)
            self.deadline = t + T3_S
            return [(self._dt_id, p) for p in self.packets[first - 1: first - 1 + count]]
        if control == END_OF_MSG_ACK:
            self.end = TransferEnd(self.da, self.pgn, "done")
        elif control == ABORT:
            self.end = TransferEnd(self.da, self.pgn, "aborted", data[1])
        return []

    def poll(self, t: float) -> list[tuple[int, bytes]]:
        if self.end is None and t > self.deadline:
            return self._abort(t, ABORT_TIMEOUT)
        return []

    def _abort(self, t: float, reason: int) -> list[tuple[int, bytes]]:
        self.end = TransferEnd(self.da, self.pgn, "timeout" if reason == ABORT_TIMEOUT else "aborted", reason)
        return [abort_frame(self.pgn, self.da, reason)]
