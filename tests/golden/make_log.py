"""Make the golden test's recorded log, tests/data/golden_recorded.log (run once; the file is checked in).

    python -m tests.golden.make_log

The log is an input of the golden test, not an output: it is checked in and never rewritten by
`python -m tests.golden --update`, so the recorded-log fingerprint does not move when the simulator
changes. It is 30 s of the bench ECU (seed 11, high vibration from 12 s, 1 ms timestamp jitter,
1 % frame loss, stamped from 1766300000 s as candump stamps frames) in candump -L format, with what a
real bus and a real file carry besides: other nodes' frames (unknown ids), frames with a flipped
payload bit (failed CRC), truncated frames (wrong DLC), a repeated frame (rolling counter repeat), a
remote and an error frame, a frame from another node on the gateway's own health id (id clash), one
frame stamped 1000 s off (a corrupted timestamp) and two unreadable lines.
"""

from __future__ import annotations

from pathlib import Path

import can

from sim.scenario import Scenario, run_scenario, with_other_nodes

LOG = Path(__file__).resolve().parent.parent / "data" / "golden_recorded.log"
SCENARIO = Scenario(duration_s=30.0, seed=11, fault="high_vibration", onset_s=12.0, ramp_s=2.0, magnitude=3.0,
                    jitter_ms=1.0, drop_rate=0.01, channel="can0", t0=1766300000.0)


def candump_line(msg: can.Message) -> str:
    """`(ts) can0 ID#DATA` as candump -L writes it (ID#R for a remote frame, the error flag in the id)."""
    if msg.is_error_frame:
        can_id = f"{msg.arbitration_id | 0x20000000:08X}"
    else:
        can_id = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    data = "R" if msg.is_remote_frame else bytes(msg.data).hex().upper()
    return f"({msg.timestamp:.6f}) can0 {can_id}#{data}"


def damaged(frames: list[can.Message]) -> list[str]:
    """The log's lines: the frames with the damage described in the module docstring."""
    lines = []
    repeated = False
    for i, msg in enumerate(frames):
        if msg.arbitration_id == 0x140 and i % 997 == 500:        # a flipped bit: the CRC fails
            bad = bytearray(msg.data)
            bad[4] ^= 0x10
            msg = can.Message(timestamp=msg.timestamp, arbitration_id=0x140, is_extended_id=False, data=bytes(bad))
        elif msg.arbitration_id == 0x141 and 3000 <= i < 3010:    # truncated: wrong DLC
            msg = can.Message(timestamp=msg.timestamp, arbitration_id=0x141, is_extended_id=False,
                              data=bytes(msg.data[:6]))
        lines.append(candump_line(msg))
        if msg.arbitration_id == 0x142 and i > 4000 and not repeated:   # sent twice: the counter repeats
            repeated = True
            lines.append(candump_line(can.Message(timestamp=msg.timestamp + 0.0002, arbitration_id=0x142,
                                                  is_extended_id=False, data=msg.data)))
    return lines


def build() -> list[str]:
    frames = with_other_nodes(run_scenario(SCENARIO).frames, rate=230.0, seed=11)
    lines = damaged(frames)
    t = lambda k: frames[k].timestamp                                  # noqa: E731
    extra = {
        2500: f"({t(2500):.6f}) can0 143#R",                             # remote frame
        3500: f"({t(3500):.6f}) can0 20000004#0000000000000000",         # error frame
        4500: f"({t(4500):.6f}) can0 050#0102030405060708",              # another node on GW_HealthStatus
        5500: f"({t(5500) + 1000.0:.6f}) can0 140#0000000000000000",     # a corrupted timestamp
        6000: "(garbage) can0 140#00",                                   # unreadable lines
        6001: "(12.5) can0 14#0011",
    }
    out = []
    for i, line in enumerate(lines):
        if i in extra:
            out.append(extra[i])
        out.append(line)
    return out


if __name__ == "__main__":
    LOG.write_text("\n".join(build()) + "\n")
    print(f"wrote {LOG} ({LOG.stat().st_size:,} bytes)")
