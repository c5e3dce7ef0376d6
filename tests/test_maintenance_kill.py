"""kill -9 of a gateway writing its fault history: at most the record being written is lost, the file
is never corrupt, and what a restart loads back is consistent (the codes' counts match the events)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

from gateway.maintenance.history import FaultHistory
from gateway.maintenance.memory import Code

CHILD = textwrap.dedent("""
    import sys
    from gateway.maintenance.history import FaultHistory
    from gateway.maintenance.memory import Code
    h = FaultHistory(sys.argv[1], "SN-KILL")
    freeze = {"t": 0.0, "fault": "egt_overtemp", "values": {"egt": 900.0},
              "padding": "x" * 4000}
    i = 0
    while True:                         # raises as fast as SQLite commits them, until killed
        i += 1
        rec = {"kind": "raised", "fault": "egt_overtemp", "spn": 520193, "fmi": 0, "occurrence_count": i}
        h.event(float(i), 1, "raised", rec, code=Code("egt_overtemp", 520193, 0, i, True), phase="LOAD",
                freeze=dict(freeze, t=float(i)))
        print(i, flush=True)            # committed
""")


def test_kill_9_while_raising_loses_at_most_the_record_being_written(tmp_path):
    path = tmp_path / "faults.sqlite"
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True)
    committed = 0
    try:
        deadline = time.monotonic() + 60
        while committed < 200 and time.monotonic() < deadline:   # well into the writing
            committed = int(child.stdout.readline())
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.wait(10)
    for line in child.stdout.read().split():     # what it reported committed before the kill landed
        committed = int(line)
    assert child.returncode == -signal.SIGKILL and committed >= 200
    with FaultHistory(path, "SN-KILL") as h:                      # a restart: the writer's lock is free again
        assert h.integrity_ok()
        events = h.events()
        codes, freeze = h.memory()
    ocs = [e["oc"] for e in events]
    assert ocs == list(range(1, len(ocs) + 1))                     # a gap-free prefix
    assert committed <= len(ocs) <= committed + 1                  # every commit kept; at most one in flight
    assert codes == [Code("egt_overtemp", 520193, 0, len(ocs), True)]   # the state matches the last event
    assert freeze["egt_overtemp"]["t"] == 1.0                      # the first raise's freeze frame


def test_a_corrupt_history_file_is_a_clear_usage_error(tmp_path):
    import pytest

    from gateway.errors import UsageError
    bad = tmp_path / "faults.sqlite"
    bad.write_bytes(b"this is not a database" * 100)
    with pytest.raises(UsageError, match="not a usable fault history"):
        FaultHistory(bad, "SN1")
