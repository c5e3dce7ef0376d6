"""The gateway's own frames: GW_HealthStatus, GW_FaultProbabilities, GW_Estimates, GW_Heartbeat.

Each frame is packed from a plan prepared once from the DBC message (the
mirror of `gateway.codec.decode`): raw = round((value - offset) / factor),
clamped to the signal's DBC [minimum, maximum] (so a posterior of exactly 1.0
or an estimate past the range never raises or wraps), shifted into place, and
then E2E-protected: 4-bit rolling counter per message in byte 1, CRC-8H2F in
byte 0 (profile 2). Tests check the frames decode with cantools to the values.
DM1 frames come from `gateway.faults.dm1`.
"""

from __future__ import annotations

import can

from gateway.codec.e2e import protect
from gateway.contract import HEALTH_STATES, HYPOTHESES, e2e_data_id

ESTIMATE_SIGNALS = (  # (state name, signal, page)
    ("rotor_speed", "RotorSpeedEst", 0),
    ("egt", "EGTEst", 0),
    ("oil_pressure", "OilPressureEst", 0),
    ("fuel_flow", "FuelFlowEst", 1),
    ("vibration", "VibrationEst", 1),
)
PROBABILITY_PAGES = (("healthy", "egt_overtemp", "hung_start"),
                     ("oil_pressure_drop", "fuel_flow_anomaly", "high_vibration"),
                     ("sensor_fault", "unknown"))
GATEWAY_STATES = ("STARTING", "RUNNING", "DEGRADED", "NO_ECU")
LOG_STATES = ("OFF", "OK", "ERROR")


class _Packer:
    """Intel-order unsigned signals of one message: value -> raw -> bits (prepared once)."""

    def __init__(self, message):
        self.length = message.length
        self.fields = {}
        for s in message.signals:
            if s.byte_order != "little_endian" or s.is_signed or s.is_float:
                raise ValueError(f"{message.name}.{s.name}: the packer handles Intel unsigned signals only")
            lo = 0 if s.minimum is None else round((s.minimum - s.offset) / s.scale)
            hi = (1 << s.length) - 1 if s.maximum is None else round((s.maximum - s.offset) / s.scale)
            self.fields[s.name] = (s.start, float(s.scale), float(s.offset), max(lo, 0), min(hi, (1 << s.length) - 1))

    def pack(self, values: dict) -> bytearray:
        word = 0
        fields = self.fields
        for name, v in values.items():
            f = fields.get(name)
            if f is None:
                continue
            start, scale, offset, lo, hi = f
            if v is None or v != v:
                raw = lo
            else:
                raw = int(round((v - offset) / scale))
                raw = lo if raw < lo else (hi if raw > hi else raw)
            word |= raw << start
        return bytearray(word.to_bytes(self.length, "little"))


class GatewayEncoder:
    def __init__(self, db):
        self.db = db
        self.messages = {n: db.get_message_by_name(n) for n in
                         ("GW_HealthStatus", "GW_FaultProbabilities", "GW_Estimates", "GW_Heartbeat")}
        self.packers = {n: _Packer(m) for n, m in self.messages.items()}
        self.data_ids = {n: e2e_data_id(m) for n, m in self.messages.items()}
        self.counters = {n: 0 for n in self.messages}
        self.own_ids = {(m.frame_id, m.is_extended_frame) for m in db.messages if "APU_GW" in m.senders}

    def _frame(self, name: str, values: dict, t: float) -> can.Message:
        m = self.messages[name]
        payload = self.packers[name].pack(values)
        protect(payload, self.data_ids[name], self.counters[name])
        self.counters[name] = (self.counters[name] + 1) & 0x0F
        return can.Message(timestamp=t, arbitration_id=m.frame_id, is_extended_id=m.is_extended_frame,
                           data=bytes(payload), is_rx=False)

    def health_status(self, t: float, health_state: str, map_hypothesis: str, map_probability: float,
                      active_faults: int, alarm_latched: bool, ecu_comm_ok: bool) -> can.Message:
        return self._frame("GW_HealthStatus", {
            "HealthState": HEALTH_STATES.index(health_state),
            "MapHypothesis": HYPOTHESES.index(map_hypothesis),
            "MapProbability": float(map_probability),
            "ActiveFaultCount": int(active_faults),
            "AlarmLatched": int(bool(alarm_latched)),
            "EcuCommOk": int(bool(ecu_comm_ok)),
        }, t)

    def fault_probabilities(self, t: float, posterior) -> list[can.Message]:
        p = {h: float(posterior[i]) for i, h in enumerate(HYPOTHESES)}
        return [self._frame("GW_FaultProbabilities", dict({"ProbPage": page}, **{f"P_{h}": p[h] for h in hyps}), t)
                for page, hyps in enumerate(PROBABILITY_PAGES)]

    def estimates(self, t: float, estimate: dict) -> list[can.Message]:
        frames = []
        for page in (0, 1):
            values = {"EstPage": page}
            for state, sig, pg in ESTIMATE_SIGNALS:
                if pg == page:
                    values[sig] = estimate.get(state)
            frames.append(self._frame("GW_Estimates", values, t))
        return frames

    def heartbeat(self, t: float, gateway_state: str, log_state: str, rx_frames: int, errors: int,
                  clashes: int) -> can.Message:
        return self._frame("GW_Heartbeat", {
            "GatewayState": GATEWAY_STATES.index(gateway_state),
            "LogState": LOG_STATES.index(log_state),
            "RxFrameCount": rx_frames & 0xFFFF,
            "ErrorCount": errors & 0xFFFF,
            "ClashCount": min(clashes, 255),
        }, t)
