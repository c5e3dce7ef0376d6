"""kill -9 of a process writing a log leaves a file readable up to about the last second."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

from gateway.recording.reader import iter_frames, summary

CHILD = textwrap.dedent("""
    import sys, time, can
    from gateway.recording import McapLog
    log = McapLog(sys.argv[1])
    t0 = time.time()
    print(t0, flush=True)
    i = 0
    while True:                      # ~200 frames/s of real (wall clock) log time, until killed
        now = time.time()
        log.frame(can.Message(timestamp=now, arbitration_id=0x140, is_extended_id=False,
                              data=i.to_bytes(8, "little")), "rx")
        i += 1
        time.sleep(max(0.0, t0 + i / 200 - time.time()))
""")


def test_kill_9_loses_at_most_about_the_last_second(tmp_path):
    path = tmp_path / "killed.mcap"
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        t0 = float(child.stdout.readline())
        time.sleep(3.0)
        t_kill = time.time()
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.wait(10)
    assert child.returncode == -signal.SIGKILL
    problems = []
    frames = [m for m, _ in iter_frames(path, problems)]
    assert problems and not summary(path)["complete"]  # no footer: it really was killed
    assert frames, "nothing readable after kill -9"
    counters = [int.from_bytes(m.data, "little") for m in frames]
    assert counters == list(range(len(counters)))      # a gap-free prefix of what was written
    assert frames[0].timestamp - t0 < 0.5
    # coverage: everything up to about one second (the chunk period) before the kill survived
    assert frames[-1].timestamp >= t_kill - 1.5, (frames[-1].timestamp - t0, t_kill - t0)
