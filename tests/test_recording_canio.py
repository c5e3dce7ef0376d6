"""python-can's own tools with .mcap: can.Logger / can.LogReader, `python -m can.logger` / `can.player`."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import can

from gateway.recording.canio import McapCanReader, McapCanWriter
from gateway.recording.reader import iter_frames, summary


def test_python_can_dispatches_mcap_to_our_plugins(tmp_path):
    path = tmp_path / "p.mcap"
    writer = can.Logger(str(path))
    assert isinstance(writer, McapCanWriter)
    sent = [can.Message(timestamp=10 + i * 0.01, arbitration_id=0x100 + i, is_extended_id=False, data=[i] * 3)
            for i in range(20)]
    sent.append(can.Message(timestamp=11, arbitration_id=0x1ABCDE, is_fd=True, data=bytes(64)))
    with can.Bus(interface="virtual", channel="canio-test", receive_own_messages=True) as bus:
        notifier = can.Notifier(bus, [writer])
        for m in sent:
            bus.send(m)
        deadline = time.time() + 5
        while writer.log.frames_written < len(sent) and time.time() < deadline:
            time.sleep(0.01)
        notifier.stop()
    writer.stop()
    reader = can.LogReader(str(path))
    assert isinstance(reader, McapCanReader)
    got = list(reader)
    assert [(m.arbitration_id, bytes(m.data), m.is_fd) for m in got] == \
        [(m.arbitration_id, bytes(m.data), m.is_fd) for m in sent]
    assert reader.problems == []


def test_python_m_can_logger_writes_a_complete_mcap(tmp_path):
    path = tmp_path / "logger.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "virtual", "-c", "x", "-f", str(path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 20
        while time.time() < deadline and not (path.exists() and path.stat().st_size > 0):
            time.sleep(0.05)
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)   # can.logger stops on KeyboardInterrupt and closes the writer
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    s = summary(path)
    assert s["complete"], (s["problems"], err)
    assert s["profile"] == "apugw" and "/can/frames" in s["channels"]


def test_python_m_can_player_plays_an_mcap(tmp_path):
    path = tmp_path / "play.mcap"
    w = McapCanWriter(path)
    for i in range(5):
        w.on_message_received(can.Message(timestamp=i * 0.01, arbitration_id=0x300 + i, is_extended_id=False,
                                          data=[i, i + 1]))
    w.stop()
    assert len(list(iter_frames(path))) == 5
    r = subprocess.run([sys.executable, "-m", "can.player", "-v", "-i", "virtual", "-c", "y", str(path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if "ID:" in ln]
    assert len(lines) == 5 and "301" in lines[1] and "01 02" in lines[1]
