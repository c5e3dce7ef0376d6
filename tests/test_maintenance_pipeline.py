"""The fault memory in the real pipeline: a simulated faulty cycle replayed with a history file, then a
restarted gateway on a python-can virtual bus asked by can-j1939 (the independent J1939 stack, as the
requester: its own RTS/CTS receiver sends the CTS and EndOfMsgAck)."""

from __future__ import annotations

import threading
import time

import can
import pytest

from gateway.cli import main
from gateway.config import load_config
from gateway.contract import load_database
from gateway.faults import FaultCatalogue
from gateway.maintenance.freeze import parse_dm4
from gateway.maintenance.history import FaultHistory
from gateway.pipeline import CollectingSink, Pipeline
from gateway.recording.reader import iter_json
from gateway.runtime.replay import replay_file

j1939 = pytest.importorskip("j1939", reason="python-can-j1939 (package can-j1939) is not installed")
from j1939.diagnostic_messages import Dm1  # noqa: E402

FAULT, ONSET, MAGNITUDE, DURATION = "oil_pressure_drop", 40.0, 85.0, 56.0   # large: raised whatever the tuning
CAT = FaultCatalogue.default()


def j1939_dtcs(payload) -> list[dict]:
    """DTCs as can-j1939's DM1 receive parser reads them (DM2 has the DM1 layout)."""
    parser = Dm1.__new__(Dm1)
    parser._data, parser._lamp_status, parser._dtc_dic_list = list(payload), {}, []
    parser._parse_dm1_receive_data()
    return parser._dtc_dic_list


@pytest.fixture(scope="module")
def cycle(tmp_path_factory):
    """A faulty cycle replayed through the pipeline with a history file: (dir, sink, pipeline)."""
    d = tmp_path_factory.mktemp("maint")
    assert main(["sim", "--fault", FAULT, "--onset", str(ONSET), "--ramp", "2", "--magnitude", str(MAGNITUDE),
                 "--duration", str(DURATION), "--seed", "4", "-o", str(d / "ecu.log")]) == 0
    db = load_database()
    with FaultHistory(d / "faults.sqlite", "SN1") as h:
        sink = CollectingSink(topics={"/apu/cycle_summary", "/apu/freeze_frame", "/apu/health"})
        p = Pipeline(db, load_config(), sink, ts_source="recorded", history=h, unit="SN1")
        replay_file(d / "ecu.log", p, progress=False)
    return d, sink, p


def test_the_cycle_summary_and_the_history_name_the_fault(cycle):
    d, sink, p = cycle
    raised = [h["event"] for h in sink.records["/apu/health"] if h["event"] and h["event"]["kind"] == "raised"]
    assert FAULT in [e["fault"] for e in raised], raised
    (summary,) = sink.records["/apu/cycle_summary"]
    f = next(f for f in summary["faults"] if f["fault"] == FAULT)
    assert f["spn"] == CAT[FAULT].spn and f["ata"] == "ATA 49-90" and f["phase"] in ("RUN", "LOAD")
    assert f["first_t"] >= ONSET and f["last_t"] >= f["first_t"] and f["peak_magnitude"] > 0
    ff = next(r for r in sink.records["/apu/freeze_frame"] if r["fault"] == FAULT)
    assert ff["t"] == f["first_t"] and ff["values"]["rotor_speed"] > 40000
    with FaultHistory(d / "faults.sqlite", "SN1", write=False) as h:
        codes, freeze = h.memory()
        kinds = [e["kind"] for e in h.events()]
    assert FAULT in {c.fault for c in codes} and not any(c.active for c in codes)
    assert freeze[FAULT]["values"] == ff["values"] and kinds[-1] == "cycle_end" and "raised" in kinds


def test_can_j1939_parses_the_dm1_the_gateway_sent_while_the_fault_was_active(cycle):
    _, sink, _ = cycle
    dm1 = [bytes(m.data) for m, d in sink.frames if d == "tx" and m.arbitration_id == 0x18FECA80]
    seen = [j1939_dtcs(p) for p in dm1]
    assert any({"spn": CAT[FAULT].spn, "fmi": CAT[FAULT].fmi, "oc": 1} in ds for ds in seen)


class J1939Tool:
    """can-j1939 as a service tool at 0xF9 on a virtual bus; the restarted gateway on the other end."""

    def __init__(self, channel, pipeline):
        self.pipeline = pipeline
        self.got: list[tuple[int, int, bytes]] = []
        self.ecu = j1939.ElectronicControlUnit()
        self.ecu.connect(interface="virtual", channel=channel)
        name = j1939.Name(arbitrary_address_capable=0, industry_group=j1939.Name.IndustryGroup.Industrial,
                          vehicle_system_instance=1, vehicle_system=1, function=1, function_instance=1,
                          ecu_instance=1, manufacturer_code=666, identity_number=1234567)
        self.ca = j1939.ControllerApplication(name, 0xF9, bypass_address_claim=True)
        self.ecu.add_ca(controller_application=self.ca)
        self.ca.subscribe(lambda prio, pgn, sa, ts, data: self.got.append((pgn, sa, bytes(data))))
        self.ca.start()
        self.gw = can.Bus(interface="virtual", channel=channel)
        self.stop = False
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        while not self.stop:
            m = self.gw.recv(0.01)
            out = self.pipeline.on_frame(m) if m is not None else self.pipeline.tick(time.time())
            for f in out:
                self.gw.send(f)

    def ask(self, pgn, da, timeout=10.0):
        n = len(self.got)
        self.ca.send_request(0, pgn, da)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for p, sa, data in self.got[n:]:
                if p == pgn and sa == 0x80:
                    return data
            time.sleep(0.02)
        raise AssertionError(f"no PGN {pgn} from 0x80 within {timeout} s; got {[(p, sa) for p, sa, _ in self.got]}")

    def close(self):
        self.stop = True
        self.thread.join(5)
        self.ca.stop()
        self.ecu.disconnect()
        self.gw.shutdown()


def test_a_restarted_gateway_answers_dm2_and_dm4_from_the_history(cycle, virtual_channel):
    d, _, first = cycle
    counts = first.diagnoser.alarms.occurrences
    with FaultHistory(d / "faults.sqlite", "SN1") as h:
        p = Pipeline(load_database(), load_config(), CollectingSink(), history=h, unit="SN1")
        assert p.diagnoser.alarms.occurrences[FAULT] == counts[FAULT]     # the next raise counts on
        t = J1939Tool(virtual_channel, p)
        try:
            dm2 = t.ask(65227, 0xFF)                                       # global: DM2 from 0x80
            assert {"spn": CAT[FAULT].spn, "fmi": CAT[FAULT].fmi, "oc": counts[FAULT]} in j1939_dtcs(dm2)
            assert j1939_dtcs(t.ask(65227, 0x80)) == j1939_dtcs(dm2)     # destination-specific: the same
            # nothing active after a restart: the "no DTC" entry (SPN 0) alone
            assert j1939_dtcs(t.ask(65226, 0x80)) == [{"spn": 0, "fmi": 0, "oc": 0}]
            dm4 = t.ask(65229, 0x80)                                       # > 8 bytes: RTS/CTS with can-j1939
            frames = {f["spn"]: f for f in parse_dm4(dm4)}
            ff = frames[CAT[FAULT].spn]
            with FaultHistory(d / "faults.sqlite", "SN1", write=False) as r:
                stored = r.memory()[1][FAULT]
            assert ff["mode"] == stored["mode"]
            assert abs(ff["values"]["rotor_speed"] - stored["values"]["rotor_speed"]) <= 0.5
            assert abs(ff["values"]["oil_pressure"] - stored["values"]["oil_pressure"]) <= 0.05
        finally:
            t.close()


def test_a_second_writer_on_the_same_history_is_refused(cycle):
    from gateway.errors import UsageError
    d, _, _ = cycle
    with FaultHistory(d / "faults.sqlite", "SN1"):
        with pytest.raises(UsageError, match="another gateway"):
            FaultHistory(d / "faults.sqlite", "SN1")


def test_replay_with_unit_fills_the_history_and_faults_history_prints_the_report(cycle, tmp_path, capsys):
    import json
    d, _, _ = cycle
    hist = tmp_path / "h.sqlite"
    log = tmp_path / "replayed.mcap"
    assert main(["replay", str(d / "ecu.log"), "--unit", "SN9", "--history", str(hist), "--store",
                 str(tmp_path / "trend.sqlite"), "--log", str(log)]) == 0
    out = capsys.readouterr().out
    assert f"cycle 1: " in out and FAULT in out.split("cycle 1:")[1]
    assert any(FAULT in [f["fault"] for f in r["faults"]] for r in iter_json(log, "/apu/cycle_summary"))
    assert any(r["fault"] == FAULT for r in iter_json(log, "/apu/freeze_frame"))
    assert main(["faults", "history", "--unit", "SN9", "--history", str(hist)]) == 0
    text = capsys.readouterr().out
    assert "ATA 49-90" in text and FAULT in text and "freeze frame at" in text and "previously active" in text
    assert main(["faults", "history", "--unit", "SN9", "--history", str(hist), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    code = next(c for c in data["codes"] if c["fault"] == FAULT)      # other codes may be raised too
    assert code["lamp"] == "red_stop" and code["ata"] == "ATA 49-90" and code["count"] >= 1
    assert FAULT in [f["fault"] for f in data["cycles"][0]["faults"]] and FAULT in data["freeze_frames"]
    assert main(["faults", "history", "--unit", "NOPE", "--history", str(tmp_path / "none.sqlite")]) == 2


def test_demo_ends_by_naming_the_fault_active_in_the_cycle(tmp_path, capsys):
    log = tmp_path / "demo.mcap"
    assert main(["demo", "--duration", str(DURATION), "--seed", "4", "--fault", FAULT, "--onset", str(ONSET),
                 "--magnitude", str(MAGNITUDE), "--log", str(log), "-q"]) == 0
    out = capsys.readouterr().out
    final = next(line for line in out.splitlines() if "final health state" in line)
    assert "active in the cycle: " in final and FAULT in final.split("active in the cycle: ")[1]
    assert f"{FAULT} (ATA 49-90, SPN {CAT[FAULT].spn} FMI 1" in out
    (summary,) = list(iter_json(log, "/apu/cycle_summary"))
    assert FAULT in [f["fault"] for f in summary["faults"]] and summary["ended_by"] == "end_of_run"
