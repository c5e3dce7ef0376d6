"""Issue 5 on a real SocketCAN vcan0, can-utils as the independent peer.

A recorded faulty scenario goes onto vcan0 with `canplayer`; the gateway runs live on
`-i socketcan -c vcan0`; `candump -L` records the bus; `cantools decode dbc/apu.dbc` on that
record shows GW_HealthStatus naming the injected fault and a DM1 carrying its code.
"""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time

import pytest

from gateway.cli import main
from gateway.faults import FaultCatalogue

pytestmark = pytest.mark.vcan

# the fault begins in the start (10 s), where the within-run reference alone never saw it: the type's
# start reference raises it in the start (issue 16)
FAULT, ONSET, MAGNITUDE, DURATION = "oil_pressure_drop", 10.0, 85.0, 56.0


def test_canplayer_scenario_gateway_raises_the_fault_and_candump_sees_it(tmp_dir, dbc_path, vcan_channel,
                                                                          can_utils, capsys):
    rec = tmp_dir / "ecu.log"
    assert main(["sim", "--fault", FAULT, "--onset", str(ONSET), "--ramp", "2", "--magnitude", str(MAGNITUDE),
                 "--duration", str(DURATION), "--seed", "4", "-o", str(rec)]) == 0
    dump = can_utils.candump(vcan_channel, tmp_dir / "candump.log")
    result: dict = {}

    def gateway():
        result["rc"] = main(["run", "-i", "socketcan", "-c", vcan_channel, "--duration", str(DURATION + 6),
                             "--log", str(tmp_dir / "run.mcap"), "-q"])

    th = threading.Thread(target=gateway, daemon=True)
    th.start()
    time.sleep(2.0)  # the gateway's socket is open well before the ECU starts
    played = can_utils.canplayer(["-I", str(rec), f"{vcan_channel}=vcan0"], timeout=DURATION + 60)
    assert played.returncode == 0, played.stderr
    th.join(DURATION + 60)
    lines = dump.stop()
    assert result.get("rc") == 0, capsys.readouterr().err
    text = "\n".join(lines) + "\n"
    dec = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(dbc_path)],
                         input=text, capture_output=True, text=True, timeout=300)
    assert dec.returncode == 0, dec.stderr
    out = dec.stdout
    health = [ln for ln in out.splitlines() if "GW_HealthStatus(" in ln]
    assert health, "no GW_HealthStatus on the bus"
    assert any(f"MapHypothesis: {FAULT}" in ln for ln in health), health[-3:]
    entry = FaultCatalogue.default()[FAULT]
    codes = set()
    for ln in out.splitlines():
        if "DM1(" in ln:
            lo = re.search(r"DTC1_SPN_Low: (\d+)", ln)
            hi = re.search(r"DTC1_SPN_High: (\d+)", ln)
            fmi = re.search(r"DTC1_FMI: (\d+)", ln)
            if lo and hi and fmi:
                codes.add((int(lo.group(1)) + (int(hi.group(1)) << 16), int(fmi.group(1))))
    bam = [ln for ln in out.splitlines() if "TP_DT(" in ln]
    # one active code travels in DM1 itself; more than one by BAM (then the code is in TP_DT data)
    assert (entry.spn, entry.fmi) in codes or bam, sorted(codes)
