"""`apugw play` timing: lateness against the recorded schedule, beside python-can's MessageSync.

Both replay the same file (a few seconds of ECU-like traffic: APU_EngineData1 10 ms,
APU_EngineData2 20 ms, APU_Control 50 ms, APU_Ambient 100 ms = 180 frames/s) at 1x onto
python-can's virtual bus, in the same run. Lateness L_k = t(send returned) - (T_start +
t_k - t_0), T_start = the moment the first frame was due; python-can's `can.player` is
MessageSync over LogReader, so the baseline is that loop measured the same way.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import can

from gateway.codec.e2e import protect
from gateway.contract import ECU_MESSAGES, e2e_data_id, load_database
from sim.player import FrameSelection, LatenessStats, PlaybackSchedule, play

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench.figure import Figure  # noqa: E402


def ecu_like_recording(path: Path, duration_s: float) -> int:
    """Write the four ECU messages on their DBC cycle times (E2E protected) to `path`; returns the count."""
    db = load_database()
    frames = []
    for name in ECU_MESSAGES:
        m = db.get_message_by_name(name)
        period = m.cycle_time / 1000.0
        phase = 0.0007 * ECU_MESSAGES.index(name)   # the ECU does not send all at the same instant
        n = int(duration_s / period)
        for k in range(n):
            sig = {s.name: (s.minimum or 0) for s in m.signals}
            sig["Counter"] = k % 16
            payload = protect(bytearray(m.encode(sig, strict=False)), e2e_data_id(m), k % 16)
            frames.append(can.Message(timestamp=100.0 + phase + k * period, arbitration_id=m.frame_id,
                                      data=bytes(payload), channel="can0"))
    frames.sort(key=lambda f: f.timestamp)
    with can.Logger(str(path)) as w:
        for f in frames:
            w.on_message_received(f)
    return len(frames)


class _Collect(LatenessStats):
    """LatenessStats that also pools into a shared one (rounds are pooled into one distribution)."""

    def __init__(self, pool: LatenessStats):
        super().__init__()
        self.pool = pool

    def add(self, lateness_s: float) -> None:
        super().add(lateness_s)
        self.pool.add(lateness_s)


def run_ours(path: Path, channel: str, pool: LatenessStats) -> None:
    import sim.player as player
    original = player.LatenessStats
    player.LatenessStats = lambda: _Collect(pool)   # the player's own measurement, pooled
    try:
        with can.Bus(interface="virtual", channel=channel):  # a receiver, as on a real bus
            play(path, lambda dst: can.Bus(interface="virtual", channel=channel), FrameSelection(rx_only=False),
                 PlaybackSchedule())
    finally:
        player.LatenessStats = original


def run_messagesync(path: Path, channel: str, pool: LatenessStats) -> None:
    with can.LogReader(str(path)) as reader, can.Bus(interface="virtual", channel=channel) as bus, \
            can.Bus(interface="virtual", channel=channel):
        t_start = None
        t0 = None
        for msg in can.MessageSync(reader, timestamps=True):
            bus.send(msg)
            now = time.perf_counter()
            if t_start is None:
                t_start, t0 = now, msg.timestamp
            pool.add(now - (t_start + msg.timestamp - t0))


def run(quick: bool = False) -> list[Figure]:
    duration, rounds = (2.0, 1) if quick else (1.5, 6)
    ours, base = LatenessStats(), LatenessStats()
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "ecu.log"
        n = ecu_like_recording(path, duration)
        for r in range(rounds):   # alternate, so a busy moment of the machine hits both alike
            run_ours(path, f"bench_player_ours{r}", ours)
            run_messagesync(path, f"bench_player_msgsync{r}", base)
    a, b = ours.summary(), base.summary()
    note = (f"{rounds}x{n} frames at {n / duration:.0f} fps, 1x, virtual bus, pooled; "
            f"baseline python-can MessageSync (can.player's loop)")
    return [
        Figure("play_lateness_p50_ms", a.p50_ms, "play_lateness_p50_ms_messagesync", b.p50_ms, note),
        Figure("play_lateness_p99_ms", a.p99_ms, "play_lateness_p99_ms_messagesync", b.p99_ms, note),
        Figure("play_lateness_max_ms", a.max_ms, "play_lateness_max_ms_messagesync", b.max_ms, note),
    ]


if __name__ == "__main__":
    for f in run(quick="--quick" in sys.argv):
        print(f)
