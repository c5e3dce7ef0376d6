"""A healthy live run counts no error (issue 19), tried as a new user would on a real vcan0.

`apugw sim` writes a clean healthy cycle as a candump log; `apugw run -i socketcan -c vcan0 --log X`
runs as a process (transmitting, as by default) while `canplayer` plays the cycle onto vcan0.
The last /gateway/stats record must count no error of any kind (before the fix, the host clock of
the live loop's ticks was compared with the kernel's receive timestamps of frames still queued:
`timestamp_backwards` by the hundred), no unknown id, clash, drop, log or transmit error, every
played frame must be in /can/frames, and no engine fault is raised.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gateway.cli import main
from gateway.recording.reader import iter_frames, iter_json

pytestmark = pytest.mark.vcan
REPO = Path(__file__).resolve().parent.parent.parent
CYCLE_S = 25.0


def test_a_clean_cycle_played_by_canplayer_ends_with_no_error_in_gateway_stats(tmp_dir, vcan_channel, can_utils):
    rec = tmp_dir / "healthy.log"
    assert main(["sim", "--duration", str(CYCLE_S), "--seed", "5", "-o", str(rec)]) == 0
    played = sum(1 for line in rec.read_text().splitlines() if line.startswith("("))
    log = tmp_dir / "run.mcap"
    before = can_utils.receivers(vcan_channel) or 0
    gw = subprocess.Popen([sys.executable, "-m", "gateway", "run", "-i", "socketcan", "-c", vcan_channel,
                           "--log", str(log), "-q", "--duration", str(CYCLE_S + 120)], cwd=REPO,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 90                  # imports in the guest are slow
        while (can_utils.receivers(vcan_channel) or 0) <= before and time.monotonic() < deadline:
            if gw.poll() is not None:
                pytest.fail(f"apugw run ended early: {gw.communicate()}")
            time.sleep(0.1)
        time.sleep(0.5)
        cp = can_utils.canplayer(["-I", str(rec), f"{vcan_channel}=vcan0"], timeout=CYCLE_S + 60)
        assert cp.returncode == 0, cp.stderr
        time.sleep(1.0)
        gw.send_signal(signal.SIGTERM)
        out, err = gw.communicate(timeout=60)
    finally:
        if gw.poll() is None:
            gw.kill()
            gw.communicate()
    assert gw.returncode == 0, err
    stats = list(iter_json(log, "/gateway/stats"))[-1]
    assert stats["frames_rx"] == played, (stats, played)
    assert stats["errors"] == {}, stats
    for key in ("unknown_ids", "clashes", "dropped", "log_errors", "tx_errors"):
        assert stats[key] == 0, (key, stats)
    rx = [m for m, d in iter_frames(log) if d == "rx"]
    assert len(rx) == played
    raised = [h for h in iter_json(log, "/apu/health") if h.get("event") and h["event"]["kind"] == "raised"]
    assert not raised, raised
    assert "0 frame errors" in err, err
