"""The live receive path (issue 19) where no vcan0 is needed: python-can's virtual bus, real MCAP.

- the pipeline counts `timestamp_backwards` against the frames before it, never against a live
  tick's host clock (which may be ahead of frames still queued in the socket);
- run_live hands the pipeline no host clock while frames come: with a clock running 0.5 s ahead
  of the bus's timestamps, healthy traffic ends with no error and every frame logged;
- open_receiver falls back to python-can's recv on a bus that is not socketcan;
- the ancillary-data parser reads the timestamp and the drop counter wherever the kernel puts them.
Tests of the batch reader itself on a real socket: tests/vcan/test_vcan_receive.py.
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time

import can

from gateway.pipeline import CollectingSink, Pipeline
from gateway.recording import McapLog
from gateway.recording.reader import iter_frames, iter_json
from gateway.runtime.live import StopFlag, run_live
from gateway.stages import ShellState
from gateway.runtime.receive import SO_RXQ_OVFL, SO_TIMESTAMPNS, BusReceiver, open_receiver, parse_control
from test_reliability_helpers import CFG, DB, steady_frames
from test_reliability_live import Sender


def test_a_tick_ahead_of_queued_frames_is_not_a_backwards_timestamp():
    p = Pipeline(DB, CFG, CollectingSink(), ts_source="bus")
    frames = steady_frames(0.2, seed=1)
    p.on_frame(frames[0])
    p.tick(frames[0].timestamp + 0.050)          # the host's clock, 50 ms ahead of the queue
    for f in frames[1:10]:
        p.on_frame(f)
    assert p.stats.errors == {}
    late = frames[9]
    p.on_frame(can.Message(timestamp=late.timestamp - 0.005, arbitration_id=0x7A0, data=b"\x00"))
    assert p.stats.errors["timestamp_backwards"] == 1     # 5 ms before the frame before it


def test_live_run_with_a_host_clock_ahead_of_the_frames_counts_no_error(tmp_path, virtual_channel):
    log = McapLog(tmp_path / "ahead.mcap")
    p = Pipeline(DB, CFG, log, ts_source="bus")
    stop = StopFlag()
    calls = {"n": 0}

    def clock_ahead():
        calls["n"] += 1
        return time.time() + 0.5

    th = threading.Thread(target=run_live, args=(lambda: can.Bus(interface="virtual", channel=virtual_channel),
                                                 p, stop), kwargs={"clock": clock_ahead, "shell": ShellState(log=log)},
                          daemon=True)
    th.start()
    time.sleep(0.2)
    sender = Sender(virtual_channel, steady_frames(3.0, seed=3))
    sender.start()
    sender.join(15)
    time.sleep(0.3)
    stop.stop = True
    th.join(10)
    log.close()
    assert not th.is_alive()
    stats = list(iter_json(tmp_path / "ahead.mcap", "/gateway/stats"))[-1]
    assert stats["errors"] == {}, stats
    assert stats["frames_rx"] == sender.sent == sum(1 for _m, d in iter_frames(tmp_path / "ahead.mcap") if d == "rx")
    # the clock is read when the bus is quiet, not per frame
    assert calls["n"] < sender.sent / 2, (calls, sender.sent)


def test_a_bus_that_is_not_socketcan_is_read_with_python_cans_recv(virtual_channel):
    bus = can.Bus(interface="virtual", channel=virtual_channel)
    tx = can.Bus(interface="virtual", channel=virtual_channel)
    try:
        rx = open_receiver(bus)
        assert isinstance(rx, BusReceiver) and rx.kernel_drops() is None
        tx.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        got = rx.receive(1.0)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x123, b"\x01\x02")]
        assert rx.receive(0.01) == []
    finally:
        bus.shutdown()
        tx.shutdown()


def _cmsg(kind: int, payload: bytes) -> bytes:
    head = struct.pack("@Nii", 16 + len(payload), socket.SOL_SOCKET, kind)
    rec = head + payload
    return rec + b"\x00" * (-len(rec) % 8)


def test_the_ancillary_data_gives_the_timestamp_and_the_drop_counter_in_any_order():
    ts = struct.pack("@ll", 1_700_000_000, 123_456_789)
    for buf in (_cmsg(SO_TIMESTAMPNS, ts) + _cmsg(SO_RXQ_OVFL, struct.pack("@I", 42)),
                _cmsg(SO_RXQ_OVFL, struct.pack("@I", 42)) + _cmsg(SO_TIMESTAMPNS, ts)):
        t, drops = parse_control(memoryview(b"\xff" * 8 + buf), 8, len(buf))
        assert t == 1_700_000_000 + 123_456_789 * 1e-9 and drops == 42
    t, drops = parse_control(memoryview(_cmsg(SO_TIMESTAMPNS, ts)), 0, 32)
    assert drops is None                          # the kernel adds the counter only once it is non-zero
    t, drops = parse_control(memoryview(b""), 0, 0)
    assert math.isnan(t) and drops is None        # no timestamp: NaN, counted by the pipeline, still logged


def test_records_written_while_the_log_is_held_read_back_and_a_close_inside_waits(tmp_path):
    log = McapLog(tmp_path / "held.mcap")
    log.add_channel("/x", {"type": "object"})
    t0 = 1000.0
    with log.held():
        for k in range(100):
            log.frame(can.Message(timestamp=t0 + k * 1e-3, arbitration_id=0x100 + k, data=bytes([k]),
                                  is_extended_id=False))
        log.json("/x", t0 + 0.2, {"k": 1})
        with log.held():                          # nested on the same thread: no self-deadlock
            log.flush()
        log.close()                               # (as from a signal handler): deferred to the batch's end
        assert not log.closed
        log.frame(can.Message(timestamp=t0 + 0.3, arbitration_id=0x7FF, data=b"\xff", is_extended_id=False))
    assert log.closed
    frames = [m for m, d in iter_frames(tmp_path / "held.mcap")]
    assert [m.arbitration_id for m in frames] == [0x100 + k for k in range(100)] + [0x7FF]
    assert [bytes(m.data) for m in frames[:100]] == [bytes([k]) for k in range(100)]
    assert list(iter_json(tmp_path / "held.mcap", "/x")) == [{"t": t0 + 0.2, "k": 1}]


def test_another_thread_writes_after_the_held_batch(tmp_path):
    log = McapLog(tmp_path / "order.mcap")
    order = []
    other = threading.Thread(target=lambda: (log.frame(can.Message(timestamp=2000.5, arbitration_id=0x2,
                                                                   is_extended_id=False)), order.append("other")))
    with log.held():
        other.start()
        other.join(0.2)                           # it waits for the lock the batch holds
        for k in range(10):
            log.frame(can.Message(timestamp=2000.0 + k * 1e-3, arbitration_id=0x1, is_extended_id=False))
        order.append("batch")
    other.join(5)
    log.close()
    assert order == ["batch", "other"]
    assert [m.arbitration_id for m, _d in iter_frames(tmp_path / "order.mcap")] == [0x1] * 10 + [0x2]
