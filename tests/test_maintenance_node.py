"""The maintenance node driven directly with FaultEvents: DM1/DM2, requests by J1939-21, NACKs,
BAM and RTS/CTS, DM3/DM11 with ACK/NACK, DM4 freeze frames, the cycle summary."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from gateway.config import load_config
from gateway.contract import HYPOTHESES, INPUT_NAMES, MEASURED_NAMES, MODES
from gateway.diagnosis.alarms import AlarmLatch, FaultEvent
from gateway.faults import FaultCatalogue
from gateway.faults.dm1 import TP_CM_BAM_ID, BamReassembler, parse_dm1
from gateway.maintenance import MaintenanceNode
from gateway.maintenance import j1939 as tp
from gateway.maintenance.freeze import FRAME_LENGTH, parse_dm4
from gateway.records import MeasurementVector

CAT = FaultCatalogue.default()
TESTER = 0xF9


@dataclass
class Step:
    """The fields of a DiagnosisStep the fault memory reads."""

    t: float
    events: list = field(default_factory=list)
    signature: np.ndarray | None = None
    posterior_list: list = field(default_factory=lambda: [1.0] + [0.0] * (len(HYPOTHESES) - 1))
    state_names: tuple = MEASURED_NAMES
    state: np.ndarray = field(default_factory=lambda: np.array([50500.0, 900.0, 350.0, 95.0, 2.0]))


def vector(t: float, mode: str = "LOAD") -> MeasurementVector:
    y = [50400.0, 905.0, 340.0, 96.0, 2.1]
    u = [float(MODES.index(mode)), 50500.0, 50.0, 40.0, 10.0, 0.0, 288.15, 101.3]
    return MeasurementVector(t, tuple(y), (True,) * 5, tuple(u), (True,) * len(INPUT_NAMES), {"oil_temp": 80.0})


def raised(t, fault, oc=1):
    e = CAT[fault]
    return FaultEvent(t, "raised", fault, e.spn, e.fmi, oc)


def cleared(t, fault, oc=1):
    e = CAT[fault]
    return FaultEvent(t, "cleared", fault, e.spn, e.fmi, oc)


class Node:
    """A MaintenanceNode with what it records and the events it tells, kept for the test to read."""

    def __init__(self, allow_clear=False, history=None, listen_only=False):
        cfg = load_config(overrides={"faults": {"allow_clear_from_bus": allow_clear}})
        self.records, self.events = [], []
        self.latch = AlarmLatch()
        self.node = MaintenanceNode(cfg, CAT, self.latch, lambda topic, t, o: self.records.append((topic, o)),
                                    lambda t, kind, text: self.events.append((kind, text)), history=history,
                                    unit="SN1", listen_only=listen_only)

    def step(self, t, events=(), mode="LOAD", signature=None, posterior=None):
        s = Step(t, list(events), signature)
        if posterior is not None:
            s.posterior_list = posterior
        for ev in events:   # the latch holds what the diagnosis raised (the pipeline's DM1 reads it)
            if ev.kind == "raised":
                self.latch.latched[ev.fault] = ev.t
                self.latch.occurrences[ev.fault] = ev.occurrence_count
            else:
                self.latch.latched.pop(ev.fault, None)
        self.node.on_step(vector(t, mode), s)

    def request(self, t, pgn, da=tp.GLOBAL, sa=TESTER, data=None):
        aid = (6 << 26) | (0xEA << 16) | (da << 8) | sa
        assert self.node.wants(aid)
        return self.node.on_frame(t, aid, bytes(data if data is not None else tp.pgn_bytes(pgn)))

    def topic(self, name):
        return [o for topic, o in self.records if topic == name]


def single(frames):
    assert len(frames) == 1, frames
    return frames[0]


def test_a_cleared_code_becomes_previously_active_with_its_count():
    n = Node()
    n.step(10.0, [raised(10.0, "egt_overtemp")])
    n.step(12.0, [cleared(12.0, "egt_overtemp")])
    n.step(14.0, [raised(14.0, "egt_overtemp", 2)])
    n.step(16.0, [cleared(16.0, "egt_overtemp", 2)])
    assert not n.topic("/apu/cycle_summary")
    aid, data = single(n.request(16.5, 65227))
    assert aid == 0x18FECB80
    (d,) = parse_dm1(data).dtcs
    assert (d.spn, d.fmi, d.oc) == (CAT["egt_overtemp"].spn, 0, 2)
    aid, data = single(n.request(16.5, 65226))
    assert aid == 0x18FECA80 and parse_dm1(data).dtcs == ()


def test_the_cycle_summary_names_a_fault_that_was_still_active_when_the_ecu_fell_silent():
    n = Node()
    for t in range(10, 50):
        n.step(float(t), [], mode="RUN")
    n.step(50.0, [raised(50.0, "oil_pressure_drop")], mode="LOAD", signature=np.array([0.1, -4.0, 0.2]))
    for t in range(51, 71):
        n.step(float(t), [], mode="COOLDOWN" if t < 65 else "SHUTDOWN",
               signature=np.array([0.1, -6.5 if t == 60 else -2.0, 0.2]))
    assert n.node.poll(72.0) == [] and not n.topic("/apu/cycle_summary")   # 2 s of silence: not yet
    n.node.poll(75.5)                                                          # 5.5 s: the cycle is over
    (s,) = n.topic("/apu/cycle_summary")
    (f,) = s["faults"]
    assert f["fault"] == "oil_pressure_drop" and f["ata"] == "ATA 49-90"
    assert (f["first_t"], f["last_t"], f["phase"]) == (50.0, 70.0, "LOAD")
    assert f["phases"] == ["LOAD", "COOLDOWN", "SHUTDOWN"] and f["peak_magnitude"] == 6.5
    assert f["end"] == "active_at_cycle_end" and s["ended_by"] == "ecu_silent"
    assert n.latch.latched == {} and n.node.alarms_reset          # the next cycle raises it again
    (d,) = parse_dm1(single(n.request(80.0, 65227))[1]).dtcs        # DM2 has it now
    assert d.spn == CAT["oil_pressure_drop"].spn and d.fmi == 1


def test_a_destination_specific_request_for_an_unserved_pgn_gets_a_nack_a_global_one_nothing():
    n = Node()
    aid, data = single(n.request(1.0, 0xFEE5, da=0x80))     # engine hours: not ours
    assert aid == 0x18E8FF80 and data[0] == tp.NACK and data[4] == TESTER
    assert tp.pgn_from(data[5:8]) == 0xFEE5
    assert n.request(1.0, 0xFEE5, da=tp.GLOBAL) == []
    assert not n.node.wants((6 << 26) | (0xEA << 16) | (0x33 << 8) | TESTER)   # to another node: not ours


def test_a_request_too_short_is_an_event_and_no_answer():
    n = Node()
    assert n.request(1.0, 0, da=0x80, data=b"\xCB") == []
    assert n.events and n.events[0][0] == "j1939_malformed"


def test_several_previously_active_codes_go_by_bam_after_a_global_request():
    n = Node()
    names = ["egt_overtemp", "oil_pressure_drop", "high_vibration"]
    n.step(1.0, [raised(1.0, f) for f in names])
    n.step(3.0, [cleared(3.0, f) for f in names])
    frames = n.request(10.0, 65227)
    assert frames[0][0] == TP_CM_BAM_ID and frames[0][1][0] == tp.BAM
    r = BamReassembler()
    pgn, payload = [x for x in (r.feed(i, d) for i, d in frames) if x][0]
    assert pgn == 65227
    assert [(d.spn, d.fmi) for d in parse_dm1(payload).dtcs] == [(CAT[f].spn, CAT[f].fmi) for f in names]


def _rts_cts(n, pgn, cts_size=None):
    """A destination-specific request answered by RTS/CTS; the tester takes the packets `cts_size` at a time."""
    rts = single(n.request(10.0, pgn, da=0x80))
    assert rts[0] == 0x1CECF980 and rts[1][0] == tp.RTS
    size, count = rts[1][1] | rts[1][2] << 8, rts[1][3]
    cm_id = (7 << 26) | (0xEC << 16) | (0x80 << 8) | TESTER
    got, nxt, t = [], 1, 10.1
    while nxt <= count:
        k = min(cts_size or count, count - nxt + 1)
        dts = n.node.on_frame(t, cm_id, bytes((tp.CTS, k, nxt, 0xFF, 0xFF)) + tp.pgn_bytes(pgn))
        assert [i for i, _ in dts] == [0x1CEBF980] * k and [d[0] for _, d in dts] == list(range(nxt, nxt + k))
        got += [d[1:] for _, d in dts]
        nxt, t = nxt + k, t + 0.1
    assert n.node.sessions
    n.node.on_frame(t, cm_id, bytes((tp.END_OF_MSG_ACK, size & 0xFF, size >> 8, count, 0xFF)) + tp.pgn_bytes(pgn))
    assert not n.node.sessions
    return b"".join(got)[:size]


def test_dm4_freeze_frame_by_rts_cts_holds_the_state_at_the_first_raise():
    n = Node()
    post = [0.02, 0.95, 0.0, 0.01, 0.0, 0.02, 0.0, 0.0]
    n.step(5.0, [raised(5.0, "egt_overtemp")], posterior=post)
    n.step(6.0, [cleared(6.0, "egt_overtemp")])
    n.step(7.0, [raised(7.0, "egt_overtemp", 2)], mode="COOLDOWN")   # a second raise: the first one's frame stays
    payload = _rts_cts(n, 65229, cts_size=2)
    assert len(payload) == 1 + FRAME_LENGTH
    (ff,) = parse_dm4(payload)
    assert (ff["spn"], ff["fmi"], ff["occurrence_count"], ff["mode"]) == (CAT["egt_overtemp"].spn, 0, 1, "LOAD")
    assert ff["values"]["rotor_speed"] == 50400.0 and abs(ff["values"]["egt"] - 905.0) < 0.032
    assert abs(ff["values"]["oil_temp"] - 80.0) < 0.032 and abs(ff["values"]["ambient_pressure"] - 101.3) < 0.006
    assert ff["estimates"]["rotor_speed"] == 50500.0
    assert abs(ff["posterior"]["egt_overtemp"] - 0.95) <= 0.002
    (rec,) = n.topic("/apu/freeze_frame")
    assert rec["fault"] == "egt_overtemp" and rec["t"] == 5.0 and rec["values"]["egt"] == 905.0


def test_rts_cts_times_out_by_frame_time_with_an_abort():
    n = Node()
    rts = single(n.request(10.0, 65242, da=0x80))               # software identification: > 8 bytes
    assert rts[1][0] == tp.RTS
    assert n.node.poll(11.0) == [] and n.node.sessions          # within T3 = 1.25 s
    aid, data = single(n.node.poll(11.3))
    assert aid == 0x1CECF980 and data[0] == tp.ABORT and data[1] == tp.ABORT_TIMEOUT
    assert not n.node.sessions and n.events[-1][0] == "j1939_transfer"


def test_a_second_transfer_to_the_same_requester_meanwhile_cannot_be_answered():
    n = Node()
    n.request(10.0, 65242, da=0x80)
    aid, data = single(n.request(10.1, 65242, da=0x80))
    assert aid == 0x18E8FF80 and data[0] == tp.CANNOT_RESPOND


def test_software_identification_by_rts_cts():
    assert _rts_cts(Node(), 65242).startswith(b"\x01apu-gateway*")


@pytest.mark.parametrize("dest", [True, False])
def test_clearing_refused_by_default_nack_when_destination_specific_and_an_event_always(dest):
    n = Node()
    n.step(1.0, [raised(1.0, "egt_overtemp")])
    out = n.request(2.0, 65235, da=0x80 if dest else tp.GLOBAL)
    if dest:
        assert single(out)[1][0] == tp.NACK
    else:
        assert out == []                                       # a global request is never NACKed
    assert n.latch.latched and [c.fault for c in n.node.memory.active()] == ["egt_overtemp"]
    kind, text = n.events[-1]
    assert kind == "clear_request" and "0xF9" in text and "refused" in text


def test_dm11_allowed_erases_the_active_codes_and_dm3_the_previous_ones_with_ack():
    n = Node(allow_clear=True)
    n.step(1.0, [raised(1.0, "egt_overtemp"), raised(1.0, "high_vibration")])
    n.step(5.0, [cleared(5.0, "high_vibration")])
    n.latch.latched["egt_overtemp"] = 1.0
    aid, data = single(n.request(6.0, 65235, da=0x80))
    assert aid == 0x18E8FF80 and data[0] == tp.ACK and tp.pgn_from(data[5:8]) == 65235
    assert n.latch.latched == {} and n.node.alarms_reset and "egt_overtemp" not in n.latch.occurrences
    assert parse_dm1(single(n.request(6.1, 65226))[1]).dtcs == ()
    assert [d.spn for d in parse_dm1(single(n.request(6.1, 65227))[1]).dtcs] == [CAT["high_vibration"].spn]
    assert single(n.request(7.0, 65228))[1][0] == tp.ACK                     # DM3 (global): ACK, erased
    assert parse_dm1(single(n.request(7.1, 65227))[1]).dtcs == ()
    assert [k for k, _ in n.events] == ["clear_request", "clear_request"]
    assert "high_vibration" in n.events[-1][1]


def test_dm1_reply_lights_the_lamp_of_each_code_severity():
    n = Node()
    n.step(1.0, [raised(1.0, "oil_pressure_drop")])
    lamps = parse_dm1(single(n.request(2.0, 65226))[1]).lamps
    assert lamps["red_stop"] == 1 and lamps["amber_warning"] == 0


def test_a_listen_only_gateway_obeys_no_clear_even_when_allowed():
    n = Node(allow_clear=True, listen_only=True)
    n.step(1.0, [raised(1.0, "egt_overtemp")])
    n.request(2.0, 65235, da=0x80)
    assert n.latch.latched and [c.fault for c in n.node.memory.active()] == ["egt_overtemp"]
    assert n.events[-1][0] == "clear_request" and "refused (listen-only)" in n.events[-1][1]


def test_the_history_keeps_raises_clear_requests_with_their_address_and_a_restart_loads_the_counts(tmp_path):
    from gateway.maintenance.history import FaultHistory
    with FaultHistory(tmp_path / "h.sqlite", "SN1") as h:
        n = Node(history=h)
        n.step(1.0, [raised(1.0, "high_vibration", 3)])
        n.step(2.0, [cleared(2.0, "high_vibration", 3)])
        n.request(2.5, 65228, da=0x80)                     # DM3 refused: still an event in the history
        n.node.finish(3.0)
    with FaultHistory(tmp_path / "h.sqlite", "SN1") as h:
        kinds = [(e["kind"], e["source_address"]) for e in h.events()]
        assert kinds == [("raised", None), ("cleared", None), ("clear_request", TESTER), ("cycle_end", None)]
        again = Node(history=h)                             # a restart on the same file
        assert again.latch.occurrences == {"high_vibration": 3}
        (d,) = parse_dm1(single(again.request(0.1, 65227))[1]).dtcs
        assert (d.spn, d.oc) == (CAT["high_vibration"].spn, 3)
        assert again.node.cycle == 2
