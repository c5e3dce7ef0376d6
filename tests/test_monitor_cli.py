"""`apugw monitor --once` end to end on a python-can virtual bus, with a peer thread sending the frames."""

from __future__ import annotations

import threading

import can

from gateway.cli import main
from test_monitor_state import bam_dm1, frame, posterior_frames

POSTERIOR = {"healthy": 0.03, "egt_overtemp": 0.94, "hung_start": 0.0, "oil_pressure_drop": 0.01,
             "fuel_flow_anomaly": 0.01, "high_vibration": 0.0, "sensor_fault": 0.005, "unknown": 0.005}


def _peer(channel: str, stop: threading.Event) -> threading.Thread:
    """A gateway and an ECU on the bus: ECU data at 10 ms, gateway frames and a 2-DTC BAM DM1 every 100 ms."""

    def send() -> None:
        bus = can.Bus(interface="virtual", channel=channel)
        try:
            k = 0
            while not stop.is_set() and k < 600:               # at most ~6 s whatever happens
                t = k * 0.01
                bus.send(frame("APU_EngineData1", {"RotorSpeed": 50123, "EGT": 955.5, "FuelFlow": 90.0}, t, k & 15))
                if k % 10 == 0:
                    j = k // 10
                    bus.send(frame("GW_HealthStatus", {"HealthState": 2, "MapHypothesis": 1, "MapProbability": 0.94,
                                                       "ActiveFaultCount": 2, "AlarmLatched": 1, "EcuCommOk": 1},
                                   t, j & 15))
                    for m in posterior_frames(POSTERIOR, t, j):
                        bus.send(m)
                    for m in bam_dm1([(520193, 0, 1), (520197, 0, 4)], 0b00000100, t):
                        bus.send(m)
                k += 1
                stop.wait(0.01)
        finally:
            bus.shutdown()

    th = threading.Thread(target=send, daemon=True)
    th.start()
    return th


def test_monitor_once_on_a_virtual_bus(virtual_channel, capsys):
    stop = threading.Event()
    th = _peer(virtual_channel, stop)
    try:
        rc = main(["monitor", "-i", "virtual", "-c", virtual_channel, "--once", "1.0"])
    finally:
        stop.set()
        th.join(5)
    out = capsys.readouterr().out
    assert rc == 0
    assert "health CAUTION" in out and "MAP egt_overtemp 94.0 %" in out
    bar = next(line for line in out.splitlines() if line.strip().startswith("egt_overtemp") and "|" in line)
    assert "94.00 %" in bar and bar.count("#") > 50
    assert "SPN 520193" in out and "SPN 520197" in out and "high_vibration" in out
    assert "rotor_speed" in out and "50123" in out
    assert "errors 0" in out.splitlines()[0], out.splitlines()[0]
    rates = next(line for line in out.splitlines() if line.strip().startswith("APU_EngineData1"))
    fps = float(rates.split()[3])
    assert 30 < fps < 200, rates                              # about 100/s; loose: a loaded CI host


def test_monitor_bad_usage_exits_2(virtual_channel, capsys):
    assert main(["monitor", "-i", "virtual", "-c", virtual_channel, "--once", "0"]) == 2
    assert "--once" in capsys.readouterr().err
    assert main(["monitor", "-i", "nosuchbus", "-c", "x", "--once", "0.1"]) == 2
    assert "unknown interface" in capsys.readouterr().err
    assert main(["monitor", "-i", "virtual", "-c", virtual_channel, "--dbc", "/nonexistent.dbc", "--once", "1"]) == 2


def test_monitor_full_screen_on_a_terminal_quits_with_q(virtual_channel):
    """On a terminal (a pty here) the monitor draws with curses and `q` ends it with exit status 0."""
    import os
    import select
    import sys
    import time

    pty = __import__("pytest").importorskip("pty")
    pid, fd = pty.fork()
    if pid == 0:  # child: the monitor on a terminal
        os.environ["TERM"] = "xterm"
        os.execv(sys.executable, [sys.executable, "-m", "gateway", "monitor", "-i", "virtual", "-c", virtual_channel])
    screen = b""

    def read_until(marker: bytes, limit_s: float) -> bool:
        nonlocal screen
        end = time.monotonic() + limit_s
        while time.monotonic() < end:
            if marker in screen:
                return True
            r, _, _ = select.select([fd], [], [], 0.1)
            if r:
                try:
                    screen += os.read(fd, 65536)
                except OSError:
                    return marker in screen
        return marker in screen

    try:
        assert read_until(b"q: quit", 20.0), screen[-500:]
        os.write(fd, b"q")
        end = time.monotonic() + 20.0
        status = None
        while time.monotonic() < end:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            read_until(b"\x00never", 0.1)  # keep draining the pty
        assert status is not None and os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0
    finally:
        try:
            os.kill(pid, 9)
            os.waitpid(pid, 0)
        except (ProcessLookupError, ChildProcessError):
            pass
        os.close(fd)
    assert b"apugw monitor" in screen and b"no GW_HealthStatus received" in screen


def test_monitor_plain_snapshots_when_stdout_is_a_pipe(virtual_channel):
    """Not a terminal: a plain snapshot every --interval; SIGINT ends it with status 0."""
    import signal
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-m", "gateway", "monitor", "-i", "virtual", "-c", virtual_channel,
                          "--interval", "0.2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = [p.stdout.readline() for _ in range(3)]
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=20)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert first[0].startswith("apugw monitor") and "(no frames yet)" in first[0]
    assert first[1].startswith("-- APU (ECU frames)")
    assert p.returncode == 0, err
