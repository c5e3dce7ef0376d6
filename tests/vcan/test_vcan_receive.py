"""The batch reader (recvmmsg) on a real SocketCAN vcan0, held to python-can's own recv loop (issue 19).

Two python-can socketcan buses listen on vcan0 at once: one read by gateway.runtime.receive's
BatchReceiver, one by python-can's `bus.recv`. Every raw socket gets its own copy of each frame
with the same kernel timestamp, so the two must give the same frames: ids, data, flags, DLC,
timestamps, direction. The frames: classic standard and extended, remote, empty, CAN FD with and
without BRS/ESI, a cansend frame from can-utils, and a burst sent faster than it is read, so the
batch reader takes many frames per system call. Then the drop counter: a socket with a tiny
receive buffer overflows; the counter the frames carry (SO_RXQ_OVFL) equals the kernel's
SO_MEMINFO count, and received + dropped = sent.
"""

from __future__ import annotations

import socket

import can
import pytest

from gateway.runtime.live import tune_socketcan
from gateway.runtime.receive import BatchReceiver, BusReceiver, kernel_drops, open_receiver

pytestmark = pytest.mark.vcan


def _key(m: can.Message) -> tuple:
    return (m.timestamp, m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame, m.is_fd,
            m.bitrate_switch, m.error_state_indicator, m.dlc, bytes(m.data), m.is_rx, m.channel)


def _variety() -> list[can.Message]:
    out = [
        can.Message(arbitration_id=0x123, data=b"\xde\xad\xbe\xef", is_extended_id=False),
        can.Message(arbitration_id=0x18FECA00, data=bytes(range(8)), is_extended_id=True),
        can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x321, is_remote_frame=True, dlc=3, is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE, is_remote_frame=True, dlc=8, is_extended_id=True),
        can.Message(arbitration_id=0x140, data=bytes(range(64)), is_fd=True, bitrate_switch=True,
                    is_extended_id=False),
        can.Message(arbitration_id=0x141, data=bytes(12), is_fd=True, error_state_indicator=True,
                    is_extended_id=False),
        can.Message(arbitration_id=0x1FFFFFFF, data=b"\x01\x02\x03", is_fd=True, is_extended_id=True),
    ]
    # a burst: queued faster than the readers read, so the batch reader takes many at once
    out += [can.Message(arbitration_id=0x600 + k % 64, data=k.to_bytes(4, "little") * 2, is_extended_id=False)
            for k in range(600)]
    return out


def _drain(receive, want: int, timeout_s: float = 0.5) -> list[can.Message]:
    got: list[can.Message] = []
    while len(got) < want:
        batch = receive(timeout_s)
        if not batch:
            break
        got.extend(batch)
    return got


def test_batch_reader_gives_the_frames_python_can_recv_gives(vcan_channel, can_utils):
    batch_bus = can.Bus(interface="socketcan", channel=vcan_channel, fd=True)
    ref_bus = can.Bus(interface="socketcan", channel=vcan_channel, fd=True)
    tx = can.Bus(interface="socketcan", channel=vcan_channel, fd=True)
    for b in (batch_bus, ref_bus):
        tune_socketcan(b)                        # room for the whole burst on both sockets
    try:
        batch = open_receiver(batch_bus)
        assert isinstance(batch, BatchReceiver), "recvmmsg should be usable on a socketcan bus on Linux"
        ref = BusReceiver(ref_bus)
        sent = _variety()
        for m in sent:
            tx.send(m)
        can_utils.cansend(vcan_channel, "00000ABC#CAFE")
        sizes = []

        def counted(timeout_s):
            frames = batch.receive(timeout_s)
            sizes.append(len(frames))
            return frames

        got = _drain(counted, len(sent) + 1)
        want = _drain(ref.receive, len(sent) + 1)
        ref_drops = kernel_drops(ref_bus)
    finally:
        for b in (batch_bus, ref_bus, tx):
            b.shutdown()
    assert ref_drops == 0 and len(want) == len(sent) + 1
    assert [_key(m) for m in got] == [_key(m) for m in want]
    assert got[-1].arbitration_id == 0xABC and got[-1].is_extended_id and bytes(got[-1].data) == b"\xca\xfe"
    assert any(m.is_fd and m.bitrate_switch for m in got) and any(m.is_remote_frame for m in got)
    assert max(sizes) > 1, sizes                  # batches, not one frame per call
    assert batch.kernel_drops() == 0


def test_the_drop_counter_the_frames_carry_is_the_kernels(vcan_channel):
    bus = can.Bus(interface="socketcan", channel=vcan_channel)
    tx = can.Bus(interface="socketcan", channel=vcan_channel)
    try:
        bus.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1)   # the kernel's minimum: a few frames
        rx = open_receiver(bus)
        assert isinstance(rx, BatchReceiver)
        n = 400
        for k in range(n):                       # nothing reads meanwhile: most are dropped
            tx.send(can.Message(arbitration_id=0x100 + k % 256, data=k.to_bytes(2, "little"), is_extended_id=False))
        got = _drain(rx.receive, n, timeout_s=0.2)
        # one more frame after the overflow carries the count of all the drops before it
        tx.send(can.Message(arbitration_id=0x7AA, data=b"\x00", is_extended_id=False))
        got += _drain(rx.receive, 1, timeout_s=0.5)
        exact = kernel_drops(bus)
    finally:
        bus.shutdown()
        tx.shutdown()
    assert 0 < len(got) < n
    assert exact is not None and exact > 0
    assert rx.kernel_drops() == exact
    assert len(got) + exact == n + 1
    assert got[-1].arbitration_id == 0x7AA
