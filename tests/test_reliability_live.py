"""Faults of the bus and the host, live, on python-can's virtual bus.

- run_live in a thread with a StopFlag; an ECU sender thread on an absolute schedule; a third bus on the
  same channel sees what the gateway transmits (decoded with cantools);
- the ECU goes silent: COMM_FAULT in /apu/health and GW_HealthStatus, NORMAL again when it resumes;
- the bus fails (recv raises, reopen fails for a while): events bus_error / bus_reopen_failed /
  bus_gap in /gateway/events, COMM_FAULT meanwhile, and the gateway carries on with the new bus;
  a transmit that finds the interface down does the same (once, however many sends fail), a full
  transmit queue is only counted;
- the log fails mid-run (a real full disk: a 64 KiB tmpfs): the gateway keeps transmitting, says so
  in GW_Heartbeat (LogState ERROR) and counts the log errors;
- `apugw run` in a subprocess (the ECU sender in the same process, so the virtual bus is shared):
  SIGTERM / SIGINT close the MCAP properly, kill -9 leaves a readable MCAP up to about the last second;
- an unwritable --log path is exit 2 with the path named.
Waits are bounded; no assertion is on speed.
"""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

import gateway.commands.run as run_cmd
from gateway.cli import main
from gateway.pipeline import Pipeline
from gateway.recording import McapLog
from gateway.recording.reader import iter_frames, iter_json, summary
from gateway.runtime.live import StopFlag, run_live
from gateway.stages import ShellState
from test_reliability_helpers import CFG, DB, engine_faults, steady_frames

REPO = Path(__file__).resolve().parent.parent
HS = DB.get_message_by_name("GW_HealthStatus")
HB = DB.get_message_by_name("GW_Heartbeat")


class Sender(threading.Thread):
    """Puts `frames` on a virtual channel at their recorded spacing (absolute schedule), skipping the
    time windows in `silent` (seconds from the start) to make the ECU go quiet."""

    def __init__(self, channel: str, frames: list[can.Message], silent: tuple[float, float] | None = None):
        super().__init__(daemon=True)
        self.channel, self.frames, self.silent = channel, frames, silent
        self.stop = threading.Event()
        self.sent = 0
        self.start_wall = None

    def run(self):
        bus = can.Bus(interface="virtual", channel=self.channel)
        try:
            t0 = self.frames[0].timestamp
            self.start_wall = time.perf_counter()
            self.start_time = time.time()            # the virtual bus stamps frames with time.time()
            for f in self.frames:
                if self.stop.is_set():
                    break
                rel = f.timestamp - t0
                if self.silent and self.silent[0] <= rel < self.silent[1]:
                    continue
                delay = self.start_wall + rel - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                bus.send(can.Message(arbitration_id=f.arbitration_id, is_extended_id=f.is_extended_id,
                                     data=f.data))
                self.sent += 1
        finally:
            bus.shutdown()


def _drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (m := bus.recv(timeout=0)) is not None:
        out.append(m)
    return out


def _health_frames(frames: list[can.Message]) -> list[tuple[float, str]]:
    return [(m.timestamp, str(DB.decode_message(m.arbitration_id, m.data)["HealthState"]))
            for m in frames if m.arbitration_id == HS.frame_id and not m.is_extended_id]


def _gateway(channel: str, log: McapLog | None, *, factory=None, **kw):
    sink = log if log is not None else __import__("gateway.pipeline", fromlist=["CollectingSink"]).CollectingSink()
    p = Pipeline(DB, CFG, sink, ts_source="bus")
    stop = StopFlag()
    res = {}
    open_bus = factory or (lambda: can.Bus(interface="virtual", channel=channel))

    def body():
        res["result"] = run_live(open_bus, p, stop, clock=time.time, shell=ShellState(log=log), **kw)
    th = threading.Thread(target=body, daemon=True)
    return p, stop, th, res


def _run_with(channel: str, log: McapLog, sender: "Sender", **gateway_kw):
    """The live gateway on `channel` while `sender` plays its traffic, then stopped and its log
    closed: (pipeline, run_live's result)."""
    p, stop, th, res = _gateway(channel, log, **gateway_kw)
    th.start()
    time.sleep(0.2)
    sender.start()
    sender.join(15)
    time.sleep(0.3)
    stop.stop = True
    th.join(10)
    assert not th.is_alive()
    log.close()
    return p, res["result"]


def test_silent_ecu_is_comm_fault_then_normal_again(tmp_path, virtual_channel):
    frames = steady_frames(4.5, seed=5)
    listener = can.Bus(interface="virtual", channel=virtual_channel)
    log = McapLog(tmp_path / "live.mcap")
    sender = Sender(virtual_channel, frames, silent=(1.5, 2.7))     # the ECU says nothing for 1.2 s
    p, result = _run_with(virtual_channel, log, sender)
    seen = _drain(listener)
    listener.shutdown()

    states = _health_frames(seen)
    t0 = sender.start_time
    during = {s for t, s in states if t0 + 1.5 < t < t0 + 3.2}
    after = [s for t, s in states if t > t0 + 3.6]
    assert "COMM_FAULT" in during, states
    assert after and after[-1] == "NORMAL", states
    health = list(iter_json(tmp_path / "live.mcap", "/apu/health"))
    seq = [h["health_state"] for h in health]
    i = seq.index("COMM_FAULT", seq.index("NORMAL"))
    assert "NORMAL" in seq[i:], seq
    assert not engine_faults(health)
    events = [e["kind"] for e in iter_json(tmp_path / "live.mcap", "/gateway/events")]
    assert events.count("comm_fault") >= 1 and events[-1] == "comm_ok"
    # every frame the gateway received is in the log
    rx = [m for m, d in iter_frames(tmp_path / "live.mcap") if d == "rx"]
    assert len(rx) == sender.sent == result.frames


class FlakyBus(can.BusABC):
    """A virtual bus whose recv fails once after `fail_after` frames (interface down)."""

    def __init__(self, channel: str, fail_after: int | None):
        self.inner = can.Bus(interface="virtual", channel=channel)
        self.fail_after = fail_after
        self.n = 0
        super().__init__(channel=channel)

    def _recv_internal(self, timeout):
        if self.fail_after is not None and self.n >= self.fail_after:
            raise can.CanOperationError("Network is down [Error Code 100]")
        m = self.inner.recv(timeout)
        if m is not None:
            self.n += 1
        return m, False

    def send(self, msg, timeout=None):
        self.inner.send(msg, timeout)

    def shutdown(self):
        super().shutdown()
        self.inner.shutdown()


def test_bus_failure_is_logged_as_a_gap_and_the_gateway_reconnects(tmp_path, virtual_channel):
    frames = steady_frames(4.0, seed=6)
    opened = {"n": 0}
    down_until = {"t": None}

    def factory():
        opened["n"] += 1
        if opened["n"] == 1:
            return FlakyBus(virtual_channel, fail_after=150)
        if down_until["t"] is None:
            down_until["t"] = time.monotonic() + 1.0       # the interface stays down for about 1 s
        if time.monotonic() < down_until["t"]:
            raise can.CanInitializationError("No such device: vcan0 is down")
        return FlakyBus(virtual_channel, fail_after=None)

    log = McapLog(tmp_path / "gap.mcap")
    sender = Sender(virtual_channel, frames)
    p, result = _run_with(virtual_channel, log, sender, factory=factory, max_backoff_s=0.4)
    ev = list(iter_json(tmp_path / "gap.mcap", "/gateway/events"))
    kinds = [e["kind"] for e in ev]
    assert "bus_error" in kinds and "bus_reopen_failed" in kinds and "bus_gap" in kinds, kinds
    gap = next(e for e in ev if e["kind"] == "bus_gap")
    assert "bus back after" in gap["text"]
    assert result.reconnects == 1
    health = [h["health_state"] for h in iter_json(tmp_path / "gap.mcap", "/apu/health")]
    assert "COMM_FAULT" in health[1:] and health[-1] == "NORMAL", health
    # frames after the reconnect were processed
    assert p.stats.frames_rx > 150 + 100
    assert kinds.index("bus_gap") < len(kinds) - 1 and kinds[-1] == "comm_ok"


class SendFailsBus(FlakyBus):
    """A virtual bus whose sends fail as socketcan's do on a downed interface (ENETDOWN, the errno in
    CanError.error_code) from the `fail_from`-th send for `fail_for` sends; receiving is untouched (the
    kernel reports the interface going down to the first call on the socket: here a send)."""

    def __init__(self, channel: str, fail_from: int, fail_for: int):
        super().__init__(channel, fail_after=None)
        self.fail_from, self.fail_for, self.sends = fail_from, fail_for, 0

    def send(self, msg, timeout=None):
        self.sends += 1
        if self.fail_from <= self.sends < self.fail_from + self.fail_for:
            raise can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN)
        self.inner.send(msg, timeout)


def test_a_transmit_that_finds_the_interface_down_is_a_bus_error_and_one_reconnect(tmp_path, virtual_channel):
    frames = steady_frames(3.0, seed=7)
    opened = {"n": 0}

    def factory():
        opened["n"] += 1
        # the first bus fails 20 sends in a row from its 30th; the reopened one keeps failing for 5 more
        # (the interface is still down just after the reopen: counted, not another reconnect)
        return SendFailsBus(virtual_channel, 30, 20) if opened["n"] == 1 else SendFailsBus(virtual_channel, 1, 5)

    log = McapLog(tmp_path / "tx.mcap")
    sender = Sender(virtual_channel, frames)
    p, result = _run_with(virtual_channel, log, sender, factory=factory, max_backoff_s=0.4)
    ev = list(iter_json(tmp_path / "tx.mcap", "/gateway/events"))
    kinds = [e["kind"] for e in ev]
    errors = [e for e in ev if e["kind"] == "bus_error"]
    assert len(errors) == 1 and "transmit failed" in errors[0]["text"], kinds
    assert "bus_gap" in kinds, kinds
    assert result.reconnects == 1 and opened["n"] == 2
    assert result.tx_errors >= 1 + 5                  # the one that lost the bus and the ones after the reopen
    assert result.sent > 30                             # and the gateway transmits again
    health = [h["health_state"] for h in iter_json(tmp_path / "tx.mcap", "/apu/health")]
    assert health[-1] == "NORMAL", health


def test_a_full_transmit_queue_is_counted_and_the_bus_kept(tmp_path, virtual_channel):
    """ENOBUFS (the queue is full: a busy bus, not a lost one) is a transmit error, not a reconnect."""
    class QueueFull(SendFailsBus):
        def send(self, msg, timeout=None):
            self.sends += 1
            if self.fail_from <= self.sends < self.fail_from + self.fail_for:
                raise can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)
            self.inner.send(msg, timeout)

    log = McapLog(tmp_path / "q.mcap")
    sender = Sender(virtual_channel, steady_frames(2.0, seed=8))
    p, result = _run_with(virtual_channel, log, sender, factory=lambda: QueueFull(virtual_channel, 10, 5))
    kinds = [e["kind"] for e in iter_json(tmp_path / "q.mcap", "/gateway/events")]
    assert "bus_error" not in kinds and result.reconnects == 0, kinds
    assert result.tx_errors == 5


def test_a_log_that_fails_mid_run_does_not_stop_the_gateway_transmitting(tiny_disk, virtual_channel):
    # unrelated frames with random payloads (zstd cannot shrink them) fill 64 KiB in well under a second
    frames = steady_frames(3.0, seed=8)
    noise = [can.Message(timestamp=f.timestamp + 0.0003, arbitration_id=0x600 + k % 32,
                         data=os.urandom(8)) for k, f in enumerate(frames)]
    noise += [can.Message(timestamp=f.timestamp + 0.0006, arbitration_id=0x620 + k % 32,
                          data=os.urandom(8)) for k, f in enumerate(frames)]
    traffic = sorted(frames + noise, key=lambda m: m.timestamp)
    listener = can.Bus(interface="virtual", channel=virtual_channel)
    log = McapLog(tiny_disk / "full.mcap")
    sender = Sender(virtual_channel, traffic)
    p, result = _run_with(virtual_channel, log, sender)
    seen = _drain(listener)
    listener.shutdown()
    assert log.failed and "No space left" in log.error
    assert p.stats.frames_rx == sender.sent          # nothing was lost by the gateway itself
    gw = [m for m in seen if (m.arbitration_id, m.is_extended_id) in p.own_ids]
    hb = [DB.decode_message(m.arbitration_id, m.data) for m in gw if m.arbitration_id == HB.frame_id]
    assert any(str(h["LogState"]) == "ERROR" for h in hb), hb
    # the gateway went on sending its frames for the whole run, after the log had failed too
    last_gw = max(m.timestamp for m in gw)
    assert last_gw > seen[-1].timestamp - 0.5
    states = _health_frames(seen)
    assert states[-1][1] == "NORMAL"
    assert log.log_errors > 0


def test_unwritable_log_path_is_exit_2_naming_it(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    bad = blocker / "sub" / "run.mcap"         # a directory cannot be made inside a file
    rc = main(["run", "-i", "virtual", "-c", f"x{uuid.uuid4().hex}", "--log", str(bad), "--duration", "0.1"])
    err = capsys.readouterr().err
    assert rc == 2
    assert str(bad) in err and "writable" in err


def test_unwritable_log_path_is_found_before_the_bus(tmp_path, capsys, monkeypatch):
    calls = []
    real = run_cmd.open_bus

    def recording(**kw):
        calls.append(kw)
        return real(**kw)
    monkeypatch.setattr(run_cmd, "open_bus", recording)
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    rc = main(["run", "-i", "virtual", "-c", f"x{uuid.uuid4().hex}", "--log", str(blocker / "x.mcap"),
               "--duration", "0.1"])
    assert rc == 2
    assert calls == []


# ----------------------------------------------------------------------------- apugw run as a process

_SCRIPT = """
import sys, threading, time
sys.path.insert(0, {tests!r})
import can
from test_reliability_helpers import steady_frames
from gateway.cli import main

channel = {channel!r}
frames = steady_frames(30.0, seed=9)

def send():
    bus = can.Bus(interface="virtual", channel=channel)
    from can.interfaces import virtual
    while len(virtual.channels.get(channel, ())) < 2:     # until the gateway's bus is open
        time.sleep(0.01)
    t0 = frames[0].timestamp
    start = time.perf_counter()
    with open({sent!r}, "w") as out:
        for k, f in enumerate(frames):
            delay = start + (f.timestamp - t0) - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            bus.send(can.Message(arbitration_id=f.arbitration_id, is_extended_id=False, data=f.data))
            out.write("%.6f %s\\n" % (time.time(), bytes(f.data).hex()))
            out.flush()

threading.Thread(target=send, daemon=True).start()
sys.exit(main(["run", "-i", "virtual", "-c", channel, "--log", {log!r}, "-q", "--duration", "60"]))
"""


def _start_run(tmp_path: Path):
    log = tmp_path / "proc.mcap"
    sent = tmp_path / "sent.txt"
    script = tmp_path / "gw.py"
    script.write_text(_SCRIPT.format(tests=str(REPO / "tests"), channel=f"proc{uuid.uuid4().hex[:6]}",
                                     sent=str(sent), log=str(log)))
    proc = subprocess.Popen([sys.executable, str(script)], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:             # wait until frames flow (imports are slow under load)
        if sent.exists() and len(sent.read_text().splitlines()) > 200:
            break
        if proc.poll() is not None:
            pytest.fail(f"apugw run ended early: {proc.communicate()}")
        time.sleep(0.1)
    return proc, log, sent


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_and_sigint_close_the_mcap_properly(tmp_path, sig):
    proc, log, sent = _start_run(tmp_path)
    time.sleep(1.5)
    proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("apugw run did not stop on the signal")
    assert proc.returncode == 0, err
    s = summary(log)
    assert s["complete"] and not s["problems"], s["problems"]
    stats = list(iter_json(log, "/gateway/stats"))
    rx = [m for m, d in iter_frames(log) if d == "rx"]
    assert stats and stats[-1]["frames_rx"] == len(rx)
    n_sent = len(sent.read_text().splitlines())
    assert n_sent - 5 <= len(rx) <= n_sent       # the sender may have sent a frame or two after the stop
    assert "frames received" in err


def test_kill_9_leaves_a_readable_mcap_up_to_about_the_last_second(tmp_path):
    proc, log, sent = _start_run(tmp_path)
    time.sleep(2.5)
    t_kill = time.time()
    proc.kill()
    proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    problems: list = []
    rx = [m for m, d in iter_frames(log, problems) if d == "rx"]
    assert rx, problems
    # everything readable is a prefix of what was sent, and it reaches to about a second before the kill
    sent_data = [line.split()[1] for line in sent.read_text().splitlines()]
    assert [bytes(m.data).hex() for m in rx] == sent_data[:len(rx)]
    assert rx[-1].timestamp >= t_kill - 2.0, (t_kill - rx[-1].timestamp)
    assert not summary(log)["complete"]
