"""Issue 17 on a real SocketCAN vcan0: the maintenance workflow with can-utils as the service tool.

Two gateways in turn (`apugw run -i socketcan -c vcan0 --unit SN --history H` as processes), one history
file. The first, clearing from the bus disabled, sees part of a faulty cycle played by `canplayer`; the ECU
falls silent, the cycle ends, and `cansend vcan0 18EAFFF9#CBFE00` (global DM2 request from 0xF9),
`18EA80F9#CBFE00` (destination-specific) are answered from 0x80 with the fault's SPN/FMI; a request for a
PGN it does not serve and a DM11 get NACKs, the DM11 an event. The second, restarted on the same history
with clearing enabled, answers DM2 with the same codes and counts before any frame of the ECU, sees the
cycle again (the fault active: DM1), ACKs a DM11 and sends an empty DM1 afterwards. `candump -L` records
the bus; cantools decodes it through the DBC (DM1, DM2, ACKM); multi-packet answers are reassembled from
the candump lines (BAM), or taken over RTS/CTS by the test acting as 0xF9 on its own socket.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from gateway.cli import main
from gateway.faults import FaultCatalogue
from gateway.monitor.j1939 import BamAssembler, parse_dm1
from gateway.recording.reader import iter_json

pytestmark = pytest.mark.vcan
REPO = Path(__file__).resolve().parent.parent.parent
FAULT, ONSET, MAGNITUDE, DURATION, PART = "oil_pressure_drop", 40.0, 85.0, 56.0, 50.0
ENTRY = FaultCatalogue.default()[FAULT]
TESTER = 0xF9


def _start_gateway(can_utils, channel, log, history, config):
    before = can_utils.receivers(channel) or 0
    gw = subprocess.Popen([sys.executable, "-m", "gateway", "run", "-i", "socketcan", "-c", channel, "--log",
                           str(log), "-q", "--duration", "400", "--unit", "SN17", "--history", str(history),
                           "--config", str(config)], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True)
    deadline = time.monotonic() + 120                 # imports in the guest are slow
    while (can_utils.receivers(channel) or 0) <= before and time.monotonic() < deadline:
        if gw.poll() is not None:
            pytest.fail(f"apugw run ended early: {gw.communicate()}")
        time.sleep(0.1)
    time.sleep(1.0)
    return gw


def _stop(gw):
    gw.send_signal(signal.SIGTERM)
    out, err = gw.communicate(timeout=120)
    assert gw.returncode == 0, err
    return out, err


class ServiceTool:
    """The service tool's own socket at 0xF9: sees the gateway's J1939 frames as they come (so the test
    waits for each answer, however far behind a loaded guest runs the gateway) and takes an RTS/CTS
    transfer the gateway starts to it."""

    def __init__(self, channel):
        self.bus = can.Bus(interface="socketcan", channel=channel,
                           can_filters=[{"can_id": 0x80, "can_mask": 0xFF, "extended": True}])

    def wait(self, match, after, timeout=60.0):
        """The first frame from 0x80 stamped after `after` that `match(id, data)` accepts, as (t, answer):
        a single frame's data, or the payload of an RTS/CTS transfer to 0xF9 (CTS and EndOfMsgAck sent)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = self.bus.recv(0.2)
            if m is None:
                continue
            d = bytes(m.data)
            if m.timestamp < after or not match(m.arbitration_id, d):
                continue
            if m.arbitration_id & 0xFFFFFF == 0xECF980 and d[0] == 16:
                return m.timestamp, self._transfer(d)
            return m.timestamp, d
        pytest.fail(f"no matching frame from 0x80 within {timeout} s")

    def _transfer(self, rts):
        size, count = rts[1] | rts[2] << 8, rts[3]
        self.bus.send(can.Message(arbitration_id=0x1CEC80F9, is_extended_id=True,
                                  data=bytes((17, count, 1, 0xFF, 0xFF)) + rts[5:8]))
        packets = {}
        deadline = time.monotonic() + 10
        while len(packets) < count and time.monotonic() < deadline:
            m = self.bus.recv(0.2)
            if m is not None and m.arbitration_id & 0xFFFFFF == 0xEBF980:
                packets[m.data[0]] = bytes(m.data[1:8])
        assert len(packets) == count, f"{len(packets)} of {count} TP.DT packets"
        self.bus.send(can.Message(arbitration_id=0x1CEC80F9, is_extended_id=True,
                                  data=bytes((19, size & 0xFF, size >> 8, count, 0xFF)) + rts[5:8]))
        return b"".join(packets[i] for i in range(1, count + 1))[:size]

    def close(self):
        self.bus.shutdown()


def answer_to(pgn):
    """Matches the gateway's answer carrying `pgn`: its single frame, a BAM of it, an RTS of it to 0xF9."""
    pb = bytes((pgn & 0xFF, pgn >> 8 & 0xFF, pgn >> 16))
    return lambda fid, d: fid == (0x18000000 | pgn << 8 | 0x80) or (
        fid & 0xFFFFFF in (0xECFF80, 0xECF980) and d[0] in (16, 32) and d[5:8] == pb)


def ack_of(pgn):
    pb = bytes((pgn & 0xFF, pgn >> 8 & 0xFF, pgn >> 16))
    return lambda fid, d: fid == 0x18E8FF80 and d[5:8] == pb


def _frames(lines):
    """(t, id, data) of candump -L lines."""
    out = []
    for ln in lines:
        m = re.match(r"\(([\d.]+)\)\s+\S+\s+([0-9A-Fa-f]+)#([0-9A-Fa-f]*)", ln)
        if m:
            out.append((float(m.group(1)), int(m.group(2), 16), bytes.fromhex(m.group(3))))
    return out


def _dms(frames, t0, pgn, t1=float("inf")):
    """The DTC lists of every DM (single frame or BAM) of `pgn` from 0x80 in [t0, t1), in order."""
    bam = BamAssembler(timeout_s=5.0)
    out = []
    for t, fid, data in frames:
        if not t0 <= t < t1 or fid & 0xFF != 0x80:
            continue
        if fid == (0x18000000 | pgn << 8 | 0x80):
            out.append(parse_dm1(data)[1])
            continue
        done = bam.feed(t, fid, data)
        if done is not None and done[1] == pgn:
            out.append(parse_dm1(done[2])[1])
    return out


def _dtcs_after(frames, t0, pgn, t1=float("inf")):
    """The DTCs of the first DM of `pgn` from 0x80 in [t0, t1) (None: none)."""
    found = _dms(frames, t0, pgn, t1)
    return found[0] if found else None


def _decoded(dbc_path, lines):
    dec = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(dbc_path)],
                         input="\n".join(lines) + "\n", capture_output=True, text=True, timeout=300)
    assert dec.returncode == 0, dec.stderr
    return dec.stdout.splitlines()


def _acks(decoded, t0, t1=float("inf")):
    """(control, address acknowledged, pgn) of each ACKM (cantools-decoded) in [t0, t1)."""
    out = []
    for ln in decoded:
        m = re.match(r"\(([\d.]+)\).*ACKM\(ControlByte: (\d+),.*AddressAcknowledged: (\d+), PGN: (\d+)\)", ln)
        if m and t0 <= float(m.group(1)) < t1:
            out.append((int(m.group(2)), int(m.group(3)), int(m.group(4))))
    return out


def test_dm2_requests_nacks_and_dm11_clearing_with_can_utils(tmp_dir, dbc_path, vcan_channel, can_utils):
    rec = tmp_dir / "ecu.log"
    assert main(["sim", "--fault", FAULT, "--onset", str(ONSET), "--ramp", "2", "--magnitude", str(MAGNITUDE),
                 "--duration", str(DURATION), "--seed", "4", "-o", str(rec)]) == 0
    part = tmp_dir / "part.log"       # the cycle up to mid-run: the fault is there when the ECU falls silent
    part.write_text("".join(ln for ln in rec.read_text().splitlines(True) if float(ln[1:ln.index(")")]) < PART))
    history = tmp_dir / "faults.sqlite"
    (tmp_dir / "g1.toml").write_text("[faults]\ncycle_end_silence_s = 2.0\n")
    (tmp_dir / "g2.toml").write_text("[faults]\nallow_clear_from_bus = true\ncycle_end_silence_s = 600.0\n")
    dump = can_utils.candump(vcan_channel, tmp_dir / "candump.log")
    tool = ServiceTool(vcan_channel)
    marks: dict[str, float] = {}
    try:
        # -- gateway 1: clearing from the bus disabled ----------------------------------------------
        gw = _start_gateway(can_utils, vcan_channel, tmp_dir / "g1.mcap", history, tmp_dir / "g1.toml")
        played = can_utils.canplayer(["-I", str(part), f"{vcan_channel}=vcan0"], timeout=PART + 120)
        assert played.returncode == 0, played.stderr
        t_played = time.time()
        # the cycle is over (ECU silent 2 s): its codes went to DM2 and DM1 was sent again, empty
        tool.wait(lambda fid, d: fid == 0x18FECA80 and d[2:6] == b"\0\0\0\0", t_played + 1.5, timeout=90)
        marks["global"] = time.time()
        can_utils.cansend(vcan_channel, "18EAFFF9#CBFE00")
        tool.wait(answer_to(65227), marks["global"])
        time.sleep(0.5)                                   # the rest of a BAM
        marks["dest"] = time.time()
        can_utils.cansend(vcan_channel, "18EA80F9#CBFE00")
        _, dest_payload = tool.wait(answer_to(65227), marks["dest"])
        marks["unsupported"] = time.time()
        can_utils.cansend(vcan_channel, "18EA80F9#E5FE00")     # engine hours, PGN 65253: not served
        tool.wait(ack_of(65253), marks["unsupported"])
        marks["dm11_refused"] = time.time()
        can_utils.cansend(vcan_channel, "18EA80F9#D3FE00")     # DM11 to 0x80
        tool.wait(ack_of(65235), marks["dm11_refused"])
        marks["g1_end"] = time.time()
        _stop(gw)
        # -- gateway 2: restarted on the same history, clearing enabled ------------------------------
        gw = _start_gateway(can_utils, vcan_channel, tmp_dir / "g2.mcap", history, tmp_dir / "g2.toml")
        marks["restart"] = time.time()
        can_utils.cansend(vcan_channel, "18EAFFF9#CBFE00")
        tool.wait(answer_to(65227), marks["restart"])
        time.sleep(0.5)
        marks["play2"] = time.time()
        played = can_utils.canplayer(["-I", str(part), f"{vcan_channel}=vcan0"], timeout=PART + 120)
        assert played.returncode == 0, played.stderr
        marks["sync"] = time.time()                        # a NACK comes once the ECU's frames before it are in
        can_utils.cansend(vcan_channel, "18EA80F9#E5FE00")
        t_sync, _ = tool.wait(ack_of(65253), marks["sync"], timeout=90)
        can_utils.cansend(vcan_channel, "18EA80F9#CAFE00")     # DM1 to 0x80: one frame, or RTS/CTS to the tool
        _, active_payload = tool.wait(lambda fid, d: fid == 0x18FECA80 or (fid & 0xFFFFFF == 0xECF980 and d[0] == 16),
                                      t_sync)
        marks["dm11"] = time.time()
        can_utils.cansend(vcan_channel, "18EA80F9#D3FE00")
        t_ack, ack = tool.wait(ack_of(65235), marks["dm11"])
        tool.wait(lambda fid, d: fid == 0x18FECA80, t_ack)   # DM1 at once, then each second
        tool.wait(lambda fid, d: fid == 0x18FECA80, t_ack + 0.5)
        time.sleep(0.3)
        marks["end"] = time.time()
        _stop(gw)
    finally:
        tool.close()
        lines = dump.stop()
    frames = _frames(lines)
    decoded = _decoded(dbc_path, lines)
    code = (ENTRY.spn, ENTRY.fmi)

    dm2 = _dtcs_after(frames, marks["global"], 65227, marks["dest"])
    assert dm2 is not None, "no DM2 from 0x80 after the global request"
    assert code in {(d.spn, d.fmi) for d in dm2}, dm2
    single = [ln for ln in decoded if "DM2(" in ln]
    if len(dm2) == 1:                                     # one code: a DM2 frame, decoded through the DBC
        assert any(f"DTC1_SPN_Low: {ENTRY.spn & 0xFFFF}," in ln and f"DTC1_FMI: {ENTRY.fmi}," in ln
                   for ln in single), single
    dest = parse_dm1(dest_payload)[1]                    # one frame, or RTS/CTS to the tool when several
    assert [(d.spn, d.fmi, d.oc) for d in dest] == [(d.spn, d.fmi, d.oc) for d in dm2]

    assert (1, TESTER, 65253) in _acks(decoded, marks["unsupported"], marks["dm11_refused"])   # NACK
    assert (1, TESTER, 65235) in _acks(decoded, marks["dm11_refused"], marks["g1_end"])        # DM11 refused
    events = [e for e in iter_json(tmp_dir / "g1.mcap", "/gateway/events") if e["kind"] == "clear_request"]
    assert len(events) == 1 and "0xF9" in events[0]["text"] and "refused" in events[0]["text"]

    again = _dtcs_after(frames, marks["restart"], 65227, marks["play2"])    # restart: the same codes, counts
    assert again is not None and [(d.spn, d.fmi, d.oc) for d in again] == [(d.spn, d.fmi, d.oc) for d in dm2]
    active = parse_dm1(active_payload)[1]
    assert code in {(d.spn, d.fmi) for d in active}, active
    oc = {(d.spn, d.fmi): d.oc for d in dm2}
    assert next(d.oc for d in active if (d.spn, d.fmi) == code) == oc[code] + 1   # the count carried on
    assert (0, TESTER, 65235) in _acks(decoded, marks["dm11"], marks["end"])                   # ACK
    assert ack[0] == 0 and ack[4] == TESTER
    t_ack = next(t for t, fid, d in frames if fid == 0x18E8FF80 and d[0] == 0 and d[5:8] == b"\xd3\xfe\x00")
    after = [(t, d) for t, fid, d in frames if fid == 0x18FECA80 and t >= t_ack]    # DM1 from the ACK on
    assert len(after) >= 2 and all(parse_dm1(d)[1] == [] for _, d in after), after[:3]
    assert after[0][0] - t_ack < 0.1                                                   # at once, then each 1 s
    assert not [1 for t, fid, d in frames if fid == 0x1CECFF80 and t >= t_ack and d[5:8] == b"\xca\xfe\x00"]
    events = [e for e in iter_json(tmp_dir / "g2.mcap", "/gateway/events") if e["kind"] == "clear_request"]
    assert len(events) == 1 and "obeyed" in events[0]["text"] and FAULT in events[0]["text"]
    out = subprocess.run([sys.executable, "-m", "gateway", "faults", "history", "--unit", "SN17", "--history",
                          str(history), "--json"], cwd=REPO, capture_output=True, text=True, timeout=120)
    hist = json.loads(out.stdout)
    reqs = [e for e in hist["events"] if e["kind"] == "clear_request"]
    assert [(e["source_address"], e["record"]["obeyed"]) for e in reqs] == [(TESTER, False), (TESTER, True)]
