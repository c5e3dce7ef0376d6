"""Reliability on a real SocketCAN vcan0 (issue 7, item 4): the interface goes down and comes back.

`apugw run -i socketcan -c vcan0 --log X` runs as a process while this test plays healthy ECU traffic
onto vcan0 (python-can socketcan, absolute schedule). Mid-run `ip link set vcan0 down`, then `up`:
the gateway must log the failure and the gap in /gateway/events, report COMM_FAULT, reconnect and
carry on (frames after the gap in the log, NORMAL again); SIGTERM then closes the MCAP properly.
One test, a few seconds of traffic: the UML guest of ../shared/vcan/vcan-uml.sh is slow.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from gateway.recording.reader import iter_frames, iter_json, summary

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from test_reliability_helpers import engine_faults, steady_frames  # noqa: E402

pytestmark = pytest.mark.vcan
REPO = Path(__file__).resolve().parent.parent.parent


def test_interface_down_and_up_is_a_logged_gap_and_the_gateway_carries_on(tmp_dir, vcan_channel, can_utils):
    log = tmp_dir / "vcan.mcap"
    before = can_utils.receivers(vcan_channel) or 0
    # the hand-made steady traffic is a made-up unit, not a healthy one of the shipped type: diagnosed within
    # the run only (as tests/test_reliability_helpers.py does; this test is about the interface going away)
    within_run = tmp_dir / "within_run.toml"
    within_run.write_text("[reference]\ncalibrated = false\n")
    gw = subprocess.Popen([sys.executable, "-m", "gateway", "run", "-i", "socketcan", "-c", vcan_channel,
                           "--log", str(log), "-q", "--duration", "120", "--config", str(within_run)], cwd=REPO,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 90                  # imports in the guest are slow
        while (can_utils.receivers(vcan_channel) or 0) <= before and time.monotonic() < deadline:
            if gw.poll() is not None:
                pytest.fail(f"apugw run ended early: {gw.communicate()}")
            time.sleep(0.1)
        time.sleep(0.5)
        frames = steady_frames(7.0, seed=12)
        state = {"sent": 0, "send_errors": 0, "t_down": None, "t_up": None}
        bus = can.Bus(interface="socketcan", channel=vcan_channel)

        def ecu():
            t0 = frames[0].timestamp
            start = time.perf_counter()
            for f in frames:
                delay = start + (f.timestamp - t0) - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                try:
                    bus.send(can.Message(arbitration_id=f.arbitration_id, is_extended_id=False, data=f.data))
                    state["sent"] += 1
                except (can.CanError, OSError):
                    state["send_errors"] += 1           # the interface is down
            state["t_end"] = time.time()
        th = threading.Thread(target=ecu, daemon=True)
        th.start()
        time.sleep(2.5)
        state["t_down"] = time.time()
        can_utils.link(vcan_channel, "down")
        time.sleep(1.5)
        can_utils.link(vcan_channel, "up")
        state["t_up"] = time.time()
        th.join(30)
        time.sleep(1.0)
        gw.send_signal(signal.SIGTERM)
        out, err = gw.communicate(timeout=60)
    finally:
        if gw.poll() is None:
            gw.kill()
            gw.communicate()
        try:
            bus.shutdown()
        except Exception:
            pass
        subprocess.run(["ip", "link", "set", vcan_channel, "up"], check=False)

    assert gw.returncode == 0, err
    s = summary(log)
    assert s["complete"], s["problems"]
    events = list(iter_json(log, "/gateway/events"))
    kinds = [e["kind"] for e in events]
    assert "bus_error" in kinds, (kinds, err)
    assert "bus_gap" in kinds, kinds
    health = list(iter_json(log, "/apu/health"))
    states = [h["health_state"] for h in health]
    assert "COMM_FAULT" in states[states.index("NORMAL"):], states
    # NORMAL again after the interface came back, until the ECU traffic ended (then it is silent: COMM_FAULT)
    at_end = [h["health_state"] for h in health if h["t"] <= state["t_end"]]
    assert at_end[-1] == "NORMAL", (states, [(h["t"] - state["t_up"], h["health_state"]) for h in health])
    assert not engine_faults(health)
    rx = [m for m, d in iter_frames(log) if d == "rx"]
    assert any(m.timestamp > state["t_up"] + 0.5 for m in rx), "no frame received after the interface came back"
    assert len(rx) >= state["sent"] * 0.9, (len(rx), state)
    assert "reconnects" in err
