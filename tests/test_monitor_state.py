"""MonitorState on frames encoded by cantools on dbc/apu.dbc (and J1939 bytes laid out by hand)."""

from __future__ import annotations

import can
import pytest

from gateway.codec.e2e import protect
from gateway.contract import HYPOTHESES, e2e_data_id, load_database
from gateway.monitor import MonitorState
from gateway.monitor.j1939 import BamAssembler, parse_dm1, pgn_of

DB = load_database()
DM1_ID = 0x18FECA80
TP_CM_ID = 0x1CECFF80
TP_DT_ID = 0x1CEBFF80
POSTERIOR = {"healthy": 0.02, "egt_overtemp": 0.01, "hung_start": 0.0, "oil_pressure_drop": 0.9,
             "fuel_flow_anomaly": 0.03, "high_vibration": 0.015, "sensor_fault": 0.005, "unknown": 0.02}
PAGES = (("healthy", "egt_overtemp", "hung_start"), ("oil_pressure_drop", "fuel_flow_anomaly", "high_vibration"),
         ("sensor_fault", "unknown"))


def frame(name: str, values: dict, t: float, counter: int = 0) -> can.Message:
    """cantools-encoded frame of `name`, E2E-protected when the DBC gives it a data id."""
    m = DB.get_message_by_name(name)
    payload = bytearray(m.encode(dict(values, CRC=0, Counter=0) if e2e_data_id(m) else values, strict=False))
    if e2e_data_id(m):
        protect(payload, e2e_data_id(m), counter)
    return can.Message(timestamp=t, arbitration_id=m.frame_id, is_extended_id=m.is_extended_frame,
                       data=bytes(payload))


def posterior_frames(p: dict, t: float, cycle: int = 0) -> list[can.Message]:
    """The three pages; the rolling counter runs on over pages and cycles (one counter per message)."""
    return [frame("GW_FaultProbabilities", dict({"ProbPage": i}, **{f"P_{h}": p[h] for h in hyps}), t,
                  (3 * cycle + i) & 15) for i, hyps in enumerate(PAGES)]


def dm1_single(spn: int, fmi: int, oc: int, amber: int = 1, t: float = 0.0, sa: int = 0x80) -> can.Message:
    m = DB.get_message_by_name("DM1")
    data = m.encode({"ProtectLampStatus": 0, "AmberWarningLampStatus": amber, "RedStopLampStatus": 0,
                     "MalfunctionIndicatorLampStatus": 0, "FlashProtectLamp": 3, "FlashAmberWarningLamp": 3,
                     "FlashRedStopLamp": 3, "FlashMalfunctionIndicatorLamp": 3,
                     "DTC1_SPN_Low": spn & 0xFFFF, "DTC1_SPN_High": spn >> 16, "DTC1_FMI": fmi, "DTC1_OC": oc,
                     "DTC1_CM": 0, "Reserved": 0xFFFF})
    return can.Message(timestamp=t, arbitration_id=(DM1_ID & ~0xFF) | sa, is_extended_id=True, data=data)


def bam_dm1(dtcs: list[tuple[int, int, int]], lamp_byte: int, t: float) -> list[can.Message]:
    """A multi-DTC DM1 by BAM, laid out from J1939-21/-73 directly (not with the gateway's encoder)."""
    payload = bytes((lamp_byte, 0xFF))
    for spn, fmi, oc in dtcs:
        payload += bytes((spn & 0xFF, (spn >> 8) & 0xFF, ((spn >> 16) << 5) | fmi, oc))
    n = -(-len(payload) // 7)
    cm = bytes((32, len(payload) & 0xFF, len(payload) >> 8, n, 0xFF, 0xCA, 0xFE, 0x00))
    out = [can.Message(timestamp=t, arbitration_id=TP_CM_ID, is_extended_id=True, data=cm)]
    for i in range(n):
        chunk = payload[7 * i:7 * i + 7]
        out.append(can.Message(timestamp=t + 0.05 * (i + 1), arbitration_id=TP_DT_ID, is_extended_id=True,
                               data=bytes((i + 1,)) + chunk + b"\xff" * (7 - len(chunk))))
    return out


def feed(state: MonitorState, msgs) -> None:
    for m in msgs:
        state.update(m)


def test_posteriors_from_the_three_pages_render_as_bars():
    s = MonitorState(DB)
    feed(s, posterior_frames(POSTERIOR, 1.0))
    assert set(s.posterior) == set(HYPOTHESES)
    for h, p in POSTERIOR.items():
        assert s.posterior[h] == pytest.approx(p, abs=2e-5)   # DBC resolution 2e-5
    lines = s.render(80)
    assert all(len(line) <= 80 for line in lines)
    bars = {line.split()[0]: line for line in lines if "|" in line and line.strip().split()[0] in HYPOTHESES}
    assert len(bars) == 8
    bar_w = 80 - 34
    assert bars["oil_pressure_drop"].count("#") == round(0.9 * bar_w)
    assert bars["hung_start"].count("#") == 0
    assert "90.00 %" in bars["oil_pressure_drop"]


def test_health_state_and_map_hypothesis():
    s = MonitorState(DB)
    s.update(frame("GW_HealthStatus", {"HealthState": 3, "MapHypothesis": 3, "MapProbability": 0.97,
                                       "ActiveFaultCount": 1, "AlarmLatched": 1, "EcuCommOk": 1}, 2.0))
    s.update(frame("GW_Heartbeat", {"GatewayState": 1, "LogState": 1, "RxFrameCount": 4321, "ErrorCount": 2,
                                    "ClashCount": 0}, 2.0))
    text = "\n".join(s.render(120))
    assert "health WARNING" in text and "MAP oil_pressure_drop 97.0 %" in text
    assert "active faults 1" in text and "alarm LATCHED" in text and "ECU comm ok" in text
    assert "gateway RUNNING" in text and "rx 4321" in text
    s.update(frame("GW_HealthStatus", {"HealthState": 5, "MapHypothesis": 0, "MapProbability": 0.5,
                                       "ActiveFaultCount": 0, "AlarmLatched": 0, "EcuCommOk": 0}, 2.1, 1))
    text = "\n".join(s.render(120))
    assert "health COMM_FAULT" in text and "ECU comm LOST" in text


def test_dm1_single_frame_codes_and_the_empty_dm1():
    s = MonitorState(DB)
    s.update(dm1_single(520193, 0, 3, t=1.0))
    text = "\n".join(s.render(100))
    assert [(d.spn, d.fmi, d.oc) for d in s.dtcs] == [(520193, 0, 3)]
    assert "SPN 520193" in text and "FMI 0" in text and "egt_overtemp" in text
    assert "lamps on: amber_warning" in text
    s.update(dm1_single(0, 0, 0, amber=0, t=2.0))            # J1939-73: no active code
    assert s.dtcs == []
    assert "no active codes" in "\n".join(s.render(100))


def test_dm1_from_another_source_address_and_a_foreign_code():
    s = MonitorState(DB)
    s.update(dm1_single(100, 1, 1, t=0.5, sa=0x03))            # SPN 100 = engine oil pressure, not ours
    assert [(d.spn, d.fmi) for d in s.dtcs] == [(100, 1)]
    assert "source 0x03" in "\n".join(s.render(100))


def test_bam_with_two_dtcs():
    s = MonitorState(DB)
    msgs = bam_dm1([(520193, 0, 2), (520195, 1, 1)], lamp_byte=0b00010100, t=3.0)
    assert len(msgs) == 3                                      # 10 bytes: CM + 2 DT
    feed(s, msgs[:2])
    assert s.dtcs == []                                        # not complete yet
    s.update(msgs[2])
    assert [(d.spn, d.fmi, d.oc) for d in s.dtcs] == [(520193, 0, 2), (520195, 1, 1)]
    assert s.lamps["amber_warning"] == 1 and s.lamps["red_stop"] == 1 and s.lamps["protect"] == 0
    text = "\n".join(s.render(100))
    assert "SPN 520193" in text and "SPN 520195" in text and "oil_pressure_drop" in text
    assert not s.errors


def test_bam_sequence_error_and_timeout_keep_the_last_codes():
    s = MonitorState(DB)
    s.update(dm1_single(520193, 0, 1, t=0.0))
    cm, dt1, dt2 = bam_dm1([(520194, 7, 1), (520196, 0, 1)], 0x04, t=1.0)
    feed(s, [cm, dt2])                                         # packet 1 lost
    assert s.errors["bam_sequence"] == 1
    assert [d.spn for d in s.dtcs] == [520193]
    late = can.Message(timestamp=dt1.timestamp + 1.0, arbitration_id=TP_DT_ID, is_extended_id=True, data=dt1.data)
    feed(s, [cm, late])
    assert s.errors["bam_timeout"] == 1 and [d.spn for d in s.dtcs] == [520193]


def test_bam_assembler_and_dm1_parser_on_a_long_transfer():
    dtcs = [(520192 + i, i % 32, i + 1) for i in range(5)]   # 22 bytes, 4 packets
    msgs = bam_dm1(dtcs, 0x01, t=0.0)
    a = BamAssembler()
    done = [a.feed(m.timestamp, m.arbitration_id, bytes(m.data)) for m in msgs]
    assert done[:-1] == [None] * (len(msgs) - 1)
    sa, pgn, payload = done[-1]
    assert (sa, pgn, len(payload)) == (0x80, 65226, 22)
    lamps, parsed = parse_dm1(payload)
    assert [(d.spn, d.fmi, d.oc) for d in parsed] == dtcs and lamps["protect"] == 1
    assert pgn_of(DM1_ID) == 65226 and pgn_of(TP_CM_ID) == 0xEC00 and pgn_of(TP_DT_ID) == 0xEB00


def test_apu_parameters_estimates_and_not_available():
    s = MonitorState(DB)
    s.update(frame("APU_EngineData1", {"RotorSpeed": 50400, "EGT": 905.3, "FuelFlow": 81.25}, 0.0))
    s.update(frame("APU_Control", {"Mode": 3, "StarterOn": 0, "SpeedSetpoint": 50500, "FuelCommand": 60,
                                   "GeneratorLoad": 40, "BleedDemand": 10}, 0.0))
    s.update(frame("GW_Estimates", {"EstPage": 0, "RotorSpeedEst": 50333, "EGTEst": 903.1, "OilPressureEst": 310.0},
                   0.0))
    m2 = DB.get_message_by_name("APU_EngineData2")
    raw = bytearray(m2.encode({"CRC": 0, "Counter": 0, "OilPressure": 300.0, "OilTemp": 80.0, "Vibration": 3.0}))
    raw[2:4] = b"\xff\xff"                                     # OilPressure not available
    protect(raw, e2e_data_id(m2), 0)
    s.update(can.Message(timestamp=0.0, arbitration_id=m2.frame_id, is_extended_id=False, data=bytes(raw)))
    assert s.value("rotor_speed") == 50400 and s.value("egt") == pytest.approx(905.3)
    assert s.value("oil_pressure") is None and s.value("vibration") == pytest.approx(3.0)
    lines = s.render(100)
    row = {line.split()[0]: line.split()[1:] for line in lines if line.startswith("  ") and len(line.split()) >= 2}
    assert row["rotor_speed"][:2] == ["50400", "50333"]
    assert row["egt"][:2] == ["905.3", "903.1"]
    assert row["oil_pressure"][:2] == ["n/a", "310.0"]
    assert "mode RUN" in "\n".join(lines) and "starter OFF" in "\n".join(lines)


def test_e2e_errors_counters_rates_and_unknown_ids():
    s = MonitorState(DB)
    for k in range(100):                                       # 10 ms cycle, counters 0..15 wrapping
        if k in (40, 41, 42):
            continue                                           # three frames lost
        s.update(frame("APU_EngineData1", {"RotorSpeed": 1000 + k, "EGT": 500, "FuelFlow": 10}, 0.01 * k, k & 15))
    assert s.errors["counter_lost"] == 3
    bad = frame("APU_EngineData1", {"RotorSpeed": 9999, "EGT": 500, "FuelFlow": 10}, 1.0, 100 & 15)
    corrupted = bytearray(bad.data)
    corrupted[2] ^= 0x01
    s.update(can.Message(timestamp=1.0, arbitration_id=0x140, is_extended_id=False, data=bytes(corrupted)))
    assert s.errors["crc"] == 1 and s.value("rotor_speed") == 1099   # a corrupted frame is not shown
    s.update(can.Message(timestamp=1.0, arbitration_id=0x140, is_extended_id=False, data=b"\x00\x01"))
    assert s.errors["dlc"] == 1
    s.update(can.Message(timestamp=1.0, arbitration_id=0x7FF, is_extended_id=False, data=b"\x00"))
    assert s.errors["unknown_id"] == 1
    st = s.messages["APU_EngineData1"]
    assert st.count == 99                                      # 97 good + the corrupted and the short one
    assert st.rate(1.0, 2.0) == pytest.approx(98 / 1.0)       # 99 frames from t=0 to t=1.0
    assert st.rate(1.0, 0.5) == pytest.approx((52 - 1) / 0.5)  # t >= 0.5: 50 frames 0.50..0.99, two at 1.0
    text = "\n".join(s.render(100, now=1.0))
    assert "APU_EngineData1" in text and "100.0" in text and "0x7FF" in text
    assert "counter_lost 3" in text and "crc 1" in text and "unknown_id 1" in text


def test_dm2_single_frame_and_by_bam_show_as_previously_active_codes_beside_dm1():
    s = MonitorState(DB)
    text = "\n".join(s.render(120))
    assert "no DM2 seen" in text
    s.update(dm1_single(520195, 1, 1, t=1.0))                                  # active: oil pressure
    m = dm1_single(520193, 0, 4, t=1.5)
    s.update(can.Message(timestamp=1.5, arbitration_id=0x18FECB80, is_extended_id=True, data=m.data))  # DM2
    text = "\n".join(s.render(120))
    active, previous = text.split("Previously active fault codes (DM2")
    assert "SPN 520195" in active and "oil_pressure_drop" in active and "520193" not in active
    assert "SPN 520193  FMI 0  OC 4" in previous and "egt_overtemp" in previous and "source 0x80" in previous
    cm, *dts = bam_dm1([(520194, 7, 2), (520196, 0, 1)], 0x04, t=2.0)
    cm = can.Message(timestamp=2.0, arbitration_id=cm.arbitration_id, is_extended_id=True,
                     data=cm.data[:5] + bytes((0xCB, 0xFE, 0x00)))           # the BAM carries PGN 65227
    feed(s, [cm, *dts])
    assert [(d.spn, d.oc) for d in s.dm2_dtcs] == [(520194, 2), (520196, 1)]
    assert [d.spn for d in s.dtcs] == [520195]                                  # DM1 untouched
