"""Load on a real SocketCAN vcan0: the gateway's loss beside candump's, in the same run.

    ../shared/vcan/vcan-uml.sh python bench/run.py --only vcan     (where the kernel has no vcan)

`cangen` offers about 8,000 frames/s (a fully loaded 1 Mbit/s bus) of unrelated ids while
`canplayer` plays the bench ECU's traffic; `apugw run -i socketcan -c vcan0 --listen-only` logs
and diagnoses, `candump -L` records, both at once. load_vcan_lost = frames offered minus frames
in the gateway's log; load_vcan_candump_lost = the same for candump's record; the gateway's
socket drop counter (SO_RXQ_OVFL / SO_MEMINFO) is in its /gateway/stats. load_vcan_hog_lost and
load_vcan_hog_candump_lost: the same run again with one busy process (a CPU-bound loop) beside
them, started before the load and stopped after it. Inside the user-mode guest every
system call is several times slower than on a real kernel, so only the comparison means
anything. Where there is no vcan0 the figures are NaN with a note.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


from bench.figure import Figure  # noqa: E402 (after the path is set)
IFACE = os.environ.get("APUGW_VCAN_IFACE", "vcan0")
GAP_MS = os.environ.get("APUGW_VCAN_GAP_MS", "0.125")   # cangen -g: 0.125 ms is 8,000 frames/s; 0: back to back


def _have_vcan() -> bool:
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        s.bind((IFACE,))
        s.close()
        return True
    except (OSError, AttributeError):
        return False


def _receivers() -> int:
    """Raw sockets bound to IFACE (/proc/net/can/rcvlist_all)."""
    try:
        text = Path("/proc/net/can/rcvlist_all").read_text()
    except OSError:
        return 0
    return sum(1 for line in text.splitlines() if line.split()[:1] == [IFACE] and line.rstrip().endswith("raw"))


def _wait_bound(n: int, gw: subprocess.Popen, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while _receivers() < n and time.monotonic() < deadline and gw.poll() is None:
        time.sleep(0.1)


def _wait_drained(log: Path, quiet_s: float = 3.0, timeout_s: float = 120.0) -> None:
    """Until the gateway's log stops growing for quiet_s (it flushes every second while frames come)."""
    deadline = time.monotonic() + timeout_s
    size, since = -1, time.monotonic()
    while time.monotonic() < deadline:
        now_size = log.stat().st_size if log.exists() else 0
        if now_size != size:
            size, since = now_size, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return
        time.sleep(0.2)


def _hog() -> subprocess.Popen:
    """One busy process (a CPU-bound loop) beside the gateway and candump."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def _measure(duration: float, hog: bool) -> dict:
    """One run: the ECU's cycle by canplayer and cangen's load at once; what the gateway and candump kept."""
    from gateway.recording.reader import iter_frames, iter_json
    from sim.scenario import Scenario, run_scenario
    import can
    n_gen = int(duration * 8000)
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        ecu = run_scenario(Scenario(duration_s=duration + 2, seed=3)).frames
        rec = d / "ecu.log"
        with can.Logger(str(rec)) as w:
            for m in ecu:
                w.on_message_received(m)
        log = d / "gw.mcap"
        gw = subprocess.Popen([sys.executable, "-m", "gateway", "run", "-i", "socketcan", "-c", IFACE,
                               "--listen-only", "--log", str(log), "-q"],
                              stderr=subprocess.PIPE, text=True)
        dump_path = d / "candump.log"
        dump = subprocess.Popen(["candump", "-L", IFACE], stdout=dump_path.open("w"), stderr=subprocess.DEVNULL)
        _wait_bound(2, gw)  # the gateway's imports are slow in a loaded guest: wait for its socket and candump's
        time.sleep(0.5)
        busy = _hog() if hog else None
        t0 = time.monotonic()
        player = subprocess.Popen(["canplayer", "-I", str(rec), f"{IFACE}=vcan0"], stderr=subprocess.DEVNULL)
        gen = subprocess.run(["cangen", IFACE, "-g", GAP_MS, "-I", "6A0", "-L", "8", "-D", "i", "-n", str(n_gen)],
                             capture_output=True, text=True)
        player.wait(timeout=duration + 60)
        offered_s = time.monotonic() - t0
        if busy is not None:
            busy.kill()
            busy.wait()
        _wait_drained(log)  # let both drain what is queued (the same wait for both)
        dump.terminate()
        dump.wait(5)
        gw.send_signal(signal.SIGTERM)  # closes its log properly
        err = gw.communicate(timeout=120)[1]
        logged = sum(1 for _m, dr in iter_frames(log) if dr == "rx")
        dumped = sum(1 for line in dump_path.read_text().splitlines() if line.startswith("("))
        stats = list(iter_json(log, "/gateway/stats"))
    return {"offered": n_gen + len(ecu), "rate": n_gen / offered_s if offered_s > 0 else math.nan,
            "gen_rc": gen.returncode, "logged": logged, "dumped": dumped, "gw_rc": gw.returncode, "err": err,
            "drops": stats[-1].get("dropped") if stats else None,
            "errors": stats[-1].get("errors") if stats else None}


def _figures(prefix: str, r: dict, what: str) -> Figure:
    note = (f"{what}: {r['offered']:,} offered at ~{r['rate']:,.0f} frames/s (cangen -g {GAP_MS}, rc {r['gen_rc']}); gateway "
            f"logged {r['logged']:,}, kernel drops on its socket {r['drops']}, frame errors {r['errors']}; "
            f"candump recorded {r['dumped']:,}")
    if r["gw_rc"] not in (0, None):
        note += f"; apugw run exit {r['gw_rc']}: {r['err'][-300:]}"
    return Figure(f"{prefix}_lost", float(r["offered"] - r["logged"]),
                  f"{prefix}_candump_lost", float(r["offered"] - r["dumped"]), note)


def run(quick: bool = False) -> list:
    if not _have_vcan():
        note = f"no {IFACE} here: run through ../shared/vcan/vcan-uml.sh"
        return [Figure("load_vcan_lost", math.nan, "load_vcan_candump_lost", math.nan, note),
                Figure("load_vcan_hog_lost", math.nan, "load_vcan_hog_candump_lost", math.nan, note)]
    duration = 5.0 if quick else 15.0
    return [_figures("load_vcan", _measure(duration, hog=False), "alone"),
            _figures("load_vcan_hog", _measure(duration, hog=True), "with a busy process beside them")]
