"""Freeze frames: the engine's state at a code's first raise, and their DM4 (PGN 65229) payload.

DM4 (J1939-73 5.7.4) is a list of freeze frames, each::

    byte 0      freeze frame length: the bytes that follow in this freeze frame (here 47)
    bytes 1-4   the DTC (SPN, FMI, CM, OC; as in DM1)
    bytes 5-12  the required parameters: SPN 899 torque mode, SPN 102 boost, SPN 190 engine speed
                (2 bytes), SPN 92 load, SPN 110 coolant temperature, SPN 84 vehicle speed (2 bytes).
                An APU has none of them within their ranges (SPN 190 ends at 8,031.875 rpm, the
                rotor runs 50,500): all "not available" (0xFF)
    bytes 13-   manufacturer specific (this gateway's layout, little endian, raw 0xFF / 0xFFxx = n/a):
                mode (1 byte, APU_Control.Mode's index), then the measured engine state and the
                ambient (FREEZE_FIELDS, 2 bytes each), the gateway's estimates of the five measured
                channels (same scaling), and the posterior of each hypothesis (1 byte, 0.4 %/bit)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from gateway.contract import HYPOTHESES, INPUT_NAMES, MEASURED_NAMES, MODES
from gateway.faults.dm1 import Dtc, encode_dtc

PGN_DM4 = 65229
# (name, resolution, offset, unit): raw = (value - offset) / resolution, 2 bytes, valid raw 0..0xFAFF
FREEZE_FIELDS = (
    ("rotor_speed", 1.0, 0.0, "rpm"),
    ("egt", 0.03125, 0.0, "K"),
    ("oil_pressure", 0.1, 0.0, "kPa"),
    ("oil_temp", 0.03125, -273.0, "degC"),
    ("fuel_flow", 0.05, 0.0, "kg/h"),
    ("vibration", 0.01, 0.0, "mm/s"),
    ("inlet_temp", 0.03125, 0.0, "K"),
    ("ambient_pressure", 0.01, 0.0, "kPa"),
)
ESTIMATE_FIELDS = tuple(f for f in FREEZE_FIELDS if f[0] in ("rotor_speed", "egt", "oil_pressure", "fuel_flow",
                                                              "vibration"))
POSTERIOR_RESOLUTION = 0.004
_MAX_RAW16 = 0xFAFF
FRAME_LENGTH = 4 + 8 + 1 + 2 * len(FREEZE_FIELDS) + 2 * len(ESTIMATE_FIELDS) + len(HYPOTHESES)


@dataclass(frozen=True)
class FreezeFrame:
    """The state at a code's first raise (values None where not valid)."""

    t: float
    fault: str
    spn: int
    fmi: int
    occurrence_count: int
    mode: str | None
    values: dict = field(default_factory=dict)       # FREEZE_FIELDS names -> value
    estimates: dict = field(default_factory=dict)    # ESTIMATE_FIELDS names -> the gateway's estimate
    posterior: dict = field(default_factory=dict)    # hypothesis -> P

    def as_dict(self) -> dict:
        return asdict(self)


def freeze_frame_of(event, m, step) -> FreezeFrame:
    """The freeze frame of a raise `event` (a FaultEvent) from the vector `m` and the step that raised it."""
    y, valid, u, u_valid = m.lists()
    values = {}
    for n, v, ok in zip(MEASURED_NAMES, y, valid):
        values[n] = _finite(v) if ok else None
    for n in ("inlet_temp", "ambient_pressure"):
        i = INPUT_NAMES.index(n)
        values[n] = _finite(u[i]) if u_valid[i] else None
    values["oil_temp"] = _finite(m.aux.get("oil_temp"))
    mode = MODES[int(u[0])] if u_valid[0] and _finite(u[0]) is not None and 0 <= int(u[0]) < len(MODES) else None
    names = list(getattr(step, "state_names", ()))
    state = getattr(step, "state", None)
    state_list = state.tolist() if state is not None else []
    estimates = {n: _finite(state_list[names.index(n)]) if n in names else None for n, *_ in ESTIMATE_FIELDS}
    post = getattr(step, "posterior_list", None) or list(getattr(step, "posterior", []))
    posterior = {h: float(p) for h, p in zip(HYPOTHESES, post)}
    return FreezeFrame(event.t, event.fault, int(event.spn), int(event.fmi), int(event.occurrence_count), mode,
                       values, estimates, posterior)


def _finite(v):
    if v is None:
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _raw16(v, resolution: float, offset: float) -> bytes:
    if v is None:
        return b"\xFF\xFF"
    raw = min(max(round((v - offset) / resolution), 0), _MAX_RAW16)
    return bytes((raw & 0xFF, raw >> 8))


def _value16(b: bytes, resolution: float, offset: float):
    raw = b[0] | b[1] << 8
    return None if raw > _MAX_RAW16 else raw * resolution + offset


def freeze_frame_bytes(ff: FreezeFrame) -> bytes:
    """One freeze frame of a DM4: its length byte and FRAME_LENGTH bytes."""
    out = bytearray((FRAME_LENGTH,))
    out += encode_dtc(Dtc(ff.spn, ff.fmi, ff.occurrence_count))
    out += b"\xFF" * 8
    out.append(MODES.index(ff.mode) if ff.mode in MODES else 0xFF)
    for name, res, off, _ in FREEZE_FIELDS:
        out += _raw16(ff.values.get(name), res, off)
    for name, res, off, _ in ESTIMATE_FIELDS:
        out += _raw16(ff.estimates.get(name), res, off)
    for h in HYPOTHESES:
        p = ff.posterior.get(h)
        out.append(0xFF if p is None else min(max(round(p / POSTERIOR_RESOLUTION), 0), 250))
    return bytes(out)


def dm4_payload(frames: list[FreezeFrame]) -> bytes:
    """The DM4 payload: the freeze frames one after the other; none: one all-"no DTC" 8-byte frame."""
    if not frames:
        return bytes((0, 0, 0, 0, 0, 0xFF, 0xFF, 0xFF))
    return b"".join(freeze_frame_bytes(f) for f in frames)


def parse_dm4(payload: bytes) -> list[dict]:
    """Inverse of dm4_payload (at the quantisation of the layout): a dict per freeze frame."""
    out, i = [], 0
    while i < len(payload) and payload[i] not in (0, 0xFF):
        n = payload[i]
        b = payload[i + 1: i + 1 + n]
        if len(b) < n or n < FRAME_LENGTH:
            raise ValueError(f"DM4 freeze frame at byte {i}: length {n}, {len(b)} bytes left")
        spn, fmi, oc = b[0] | b[1] << 8 | (b[2] >> 5) << 16, b[2] & 0x1F, b[3] & 0x7F
        k = 12
        rec = {"spn": spn, "fmi": fmi, "occurrence_count": oc,
               "mode": MODES[b[k]] if b[k] < len(MODES) else None, "values": {}, "estimates": {}, "posterior": {}}
        k += 1
        for name, res, off, _ in FREEZE_FIELDS:
            rec["values"][name] = _value16(b[k:k + 2], res, off)
            k += 2
        for name, res, off, _ in ESTIMATE_FIELDS:
            rec["estimates"][name] = _value16(b[k:k + 2], res, off)
            k += 2
        for h in HYPOTHESES:
            rec["posterior"][h] = None if b[k] > 250 else b[k] * POSTERIOR_RESOLUTION
            k += 1
        out.append(rec)
        i += 1 + n
    return out
