"""Recording figures: McapLog.frame() throughput beside per-frame json.dumps + mcap add_message and
python-can's BLFWriter (the fastest python-can file format), and the read-back rates."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path as _Path

sys.path.insert(0, str(_Path(__file__).resolve().parent.parent))
from bench.figure import Figure  # noqa: E402
import tempfile
import time

import can


def _frames(n: int) -> list[can.Message]:
    return [can.Message(timestamp=1.7e9 + i * 125e-6, arbitration_id=0x140 + i % 4, is_extended_id=False,
                        data=os.urandom(8), channel="vcan0") for i in range(n)]


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def run(quick: bool) -> list:
    from mcap.writer import Writer

    from gateway.recording import McapLog
    from gateway.recording.reader import iter_frames
    from gateway.recording.logfiles import read_frames

    n = 20_000 if quick else 100_000
    repeats = 2 if quick else 3
    msgs = _frames(n)
    tmp = tempfile.mkdtemp(prefix="bench-rec-")
    path = os.path.join(tmp, "a.mcap")

    def ours():
        log = McapLog(path)
        for m in msgs:
            log.frame(m, "rx", "bus")
        log.close()

    def baseline_json():
        with open(os.path.join(tmp, "b.mcap"), "wb") as f:
            w = Writer(f, chunk_size=64 * 1024)
            w.start("apugw", "bench")
            sid = w.register_schema("f", "jsonschema", b"{}")
            cid = w.register_channel("/can/frames", "json", sid)
            for m in msgs:
                d = json.dumps({"t": m.timestamp, "id": m.arbitration_id, "ext": m.is_extended_id, "fd": m.is_fd,
                                "brs": m.bitrate_switch, "esi": m.error_state_indicator, "rtr": m.is_remote_frame,
                                "err": m.is_error_frame, "dlc": m.dlc, "data": m.data.hex(), "channel": m.channel,
                                "dir": "rx", "ts_src": "bus"}, separators=(",", ":")).encode()
                ns = int(m.timestamp * 1e9)
                w.add_message(cid, ns, d, ns)
            w.finish()

    def baseline_blf():
        w = can.BLFWriter(os.path.join(tmp, "c.blf"))
        for m in msgs:
            w.on_message_received(m)
        w.stop()

    t_ours = _best(ours, repeats)
    t_json = _best(baseline_json, repeats)
    t_blf = _best(baseline_blf, repeats)
    size = os.path.getsize(path)
    t_read = _best(lambda: sum(1 for _ in iter_frames(path)), 1)
    can.Logger(os.path.join(tmp, "d.log")).stop()
    w = can.Logger(os.path.join(tmp, "d.log"))
    for m in msgs:
        w.on_message_received(m)
    w.stop()
    t_readlog = _best(lambda: sum(1 for _ in read_frames(os.path.join(tmp, "d.log"), [])), 1)
    t_pclog = _best(lambda: sum(1 for _ in can.LogReader(os.path.join(tmp, "d.log"))), 1)
    return [
        Figure("mcap_frame_write_fps", n / t_ours, "json_dumps_add_message_fps", n / t_json,
               f"McapLog.frame, {n} frames, zstd 64 KiB chunks closed each log-second"),
        Figure("mcap_frame_write_vs_blf_fps", n / t_ours, "python_can_blfwriter_fps", n / t_blf,
               "same frames through can.BLFWriter"),
        Figure("mcap_bytes_per_frame", size / n, None, None, "random 8-byte payloads (incompressible)"),
        Figure("mcap_frame_read_fps", n / t_read, None, None, "reader.iter_frames (sequential, CRC-checked)"),
        Figure("log_read_frames_fps", n / t_readlog, "python_can_log_reader_fps", n / t_pclog,
               "logfiles.read_frames on candump -L vs can.LogReader"),
    ]


if __name__ == "__main__":
    for f in run("--quick" in sys.argv):
        print(f)
