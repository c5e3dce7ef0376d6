"""DM1 payloads and BAM transport decode with the DBC's DM1/TP messages to the catalogue's SPN/FMI/OC."""

import can
import pytest

from gateway.contract import HYPOTHESES, load_database
from gateway.faults import FaultCatalogue
from gateway.faults.dm1 import (DM1_ID, PGN_DM1, TP_CM_BAM_ID, TP_DT_ID, BamReassembler, Dtc, dm1_frames,
                                dm1_payload, parse_dm1)


@pytest.fixture(scope="module")
def db():
    return load_database()


def test_catalogue_covers_every_hypothesis_with_proprietary_spns():
    cat = FaultCatalogue.default()
    assert [e.name for e in cat] == list(HYPOTHESES)
    spns = [e.spn for e in cat.faults()]
    assert len(set(spns)) == len(spns) and all(520192 <= s <= 524287 for s in spns)
    assert {e.fmi for e in cat.faults()} <= {0, 1, 2, 7, 11}
    assert cat["oil_pressure_drop"].fmi == 1 and cat["hung_start"].fmi == 7
    assert all(e.ata.startswith("ATA 49") for e in cat.faults())


def test_single_dtc_decodes_with_the_dbc(db):
    cat = FaultCatalogue.default()
    e = cat["oil_pressure_drop"]
    (fid, data), = dm1_frames([Dtc(e.spn, e.fmi, 3)], {e.lamp})
    msg = db.get_message_by_name("DM1")
    assert fid == DM1_ID and msg.frame_id == fid and len(data) == 8
    sig = msg.decode(data, decode_choices=False)
    assert sig["DTC1_SPN_Low"] + (sig["DTC1_SPN_High"] << 16) == e.spn
    assert sig["DTC1_FMI"] == e.fmi and sig["DTC1_OC"] == 3 and sig["DTC1_CM"] == 0
    assert sig["RedStopLampStatus"] == 1 and sig["AmberWarningLampStatus"] == 0


def test_no_dtc_is_all_zero_with_lamps_off(db):
    (fid, data), = dm1_frames([], set())
    sig = db.get_message_by_name("DM1").decode(data, decode_choices=False)
    assert sig["DTC1_SPN_Low"] == 0 and sig["DTC1_SPN_High"] == 0 and sig["DTC1_FMI"] == 0
    assert all(sig[k] == 0 for k in ("ProtectLampStatus", "AmberWarningLampStatus", "RedStopLampStatus",
                                     "MalfunctionIndicatorLampStatus"))
    assert parse_dm1(data).dtcs == ()


def test_several_dtcs_go_by_bam_and_reassemble(db):
    cat = FaultCatalogue.default()
    entries = [cat["egt_overtemp"], cat["high_vibration"], cat["sensor_fault"]]
    dtcs = [Dtc(e.spn, e.fmi, i + 1) for i, e in enumerate(entries)]
    frames = dm1_frames(dtcs, {e.lamp for e in entries})
    assert frames[0][0] == TP_CM_BAM_ID and all(f[0] == TP_DT_ID for f in frames[1:])
    cm = db.get_message_by_name("TP_CM_BAM")
    assert cm.frame_id == TP_CM_BAM_ID and db.get_message_by_name("TP_DT").frame_id == TP_DT_ID
    sig = cm.decode(frames[0][1])
    assert sig["ControlByte"] == 32 and sig["PGN"] == PGN_DM1
    assert sig["TotalMessageSize"] == 2 + 4 * 3 and sig["TotalPackets"] == len(frames) - 1
    seqs = [db.get_message_by_name("TP_DT").decode(d)["SequenceNumber"] for _, d in frames[1:]]
    assert seqs == list(range(1, len(frames)))
    r = BamReassembler()
    out = [r.feed(fid, d) for fid, d in frames]
    pgn, payload = out[-1]
    assert pgn == PGN_DM1 and payload == dm1_payload(dtcs, {e.lamp for e in entries})
    parsed = parse_dm1(payload)
    assert [(d.spn, d.fmi, d.oc) for d in parsed.dtcs] == [(e.spn, e.fmi, i + 1) for i, e in enumerate(entries)]
    assert parsed.lamps["amber_warning"] == 1 and parsed.lamps["malfunction"] == 1 and parsed.lamps["red_stop"] == 0


def test_dm1_frames_go_on_a_virtual_bus():
    cat = FaultCatalogue.default()
    e = cat["egt_overtemp"]
    with can.Bus(interface="virtual", channel="dm1test", receive_own_messages=True) as bus:
        for fid, data in dm1_frames([Dtc(e.spn, e.fmi, 1)], {e.lamp}):
            bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=True))
        got = bus.recv(1.0)
    assert got.arbitration_id == DM1_ID and parse_dm1(bytes(got.data)).dtcs[0].spn == e.spn


@pytest.mark.parametrize("names", [["fuel_flow_anomaly"], ["egt_overtemp", "oil_pressure_drop", "unknown"]])
def test_python_can_j1939_parses_our_dm1(names):
    j1939 = pytest.importorskip("j1939", reason="python-can-j1939 (package can-j1939) is not installed")
    from j1939.diagnostic_messages import Dm1, DtcLamp

    cat = FaultCatalogue.default()
    entries = [cat[n] for n in names]
    payload = dm1_payload([Dtc(e.spn, e.fmi, i + 5) for i, e in enumerate(entries)], {e.lamp for e in entries})
    parser = Dm1.__new__(Dm1)               # its receive-side parser, without an ECU on a bus
    parser._data, parser._lamp_status, parser._dtc_dic_list = list(payload), {}, []
    parser._parse_dm1_receive_data()
    assert parser._dtc_dic_list == [{"spn": e.spn, "fmi": e.fmi, "oc": i + 5} for i, e in enumerate(entries)]
    lamp_key = {"amber_warning": "awl", "red_stop": "rsl", "malfunction": "mil", "protect": "pl"}
    for e in entries:
        assert parser._lamp_status[lamp_key[e.lamp]] == DtcLamp.ON


def test_apugw_faults_prints_table_and_json(capsys):
    import json

    from gateway.cli import main

    assert main(["faults"]) == 0
    out = capsys.readouterr().out
    assert "oil_pressure_drop" in out and "520195" in out and "ATA 49-90" in out
    assert main(["faults", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert [d["name"] for d in data] == list(HYPOTHESES)
