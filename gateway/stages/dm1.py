"""The DM1 message of the latched fault codes, as CAN frames to send."""

from __future__ import annotations

import can

from gateway.faults import dm1 as dm1_codec


def dm1_messages(catalogue, codes: tuple, occurrences: dict, t: float) -> list[can.Message]:
    """DM1 at t with `codes` (latched, in order): each code's catalogue entry gives its SPN, FMI and
    lamp (a code without an SPN is not a DTC), `occurrences` its occurrence count (1 when unknown);
    one frame for up to one DTC, J1939-21 BAM for more (gateway.faults.dm1)."""
    dtcs, lamps = [], set()
    for fault in codes:
        e = catalogue[fault]
        if e.spn is None:
            continue
        dtcs.append(dm1_codec.Dtc(e.spn, e.fmi, occurrences.get(fault, 1)))
        if e.lamp:
            lamps.add(e.lamp)
    return [can.Message(timestamp=t, arbitration_id=fid, is_extended_id=True, data=data, is_rx=False)
            for fid, data in dm1_codec.dm1_frames(dtcs, lamps)]
