"""Receiving frames for the live loop: in batches from a SocketCAN socket, or one by one from python-can.

`open_receiver(bus)` gives the live loop something with `receive(timeout_s) -> list[can.Message]`
(empty when nothing came within the timeout) and `kernel_drops() -> int | None`:

- `BatchReceiver` (a python-can `socketcan` bus on Linux): one `recvmmsg(2)` system call takes
  every frame queued on the bus's own socket, up to `batch`, with its kernel receive timestamp
  (SO_TIMESTAMPNS, which python-can turns on) and the socket's drop counter (SO_RXQ_OVFL: the
  kernel attaches ``sk_drops`` at the time the frame was queued, and only once it is non-zero).
  The call blocks until the first frame or the socket's receive timeout (SO_RCVTIMEO) and then
  returns what is queued without waiting more (MSG_WAITFORONE), so a busy bus costs one system
  call per batch instead of python-can's three per frame (a clock read in BusABC.recv, select,
  recvmsg). Each frame becomes the `can.Message` python-can's `capture_message` makes of it
  (the same `dissect_can_frame`, flags, timestamp arithmetic and channel): tests/vcan hold the
  two to the same frames. The bus is kept for everything else (sending, filters, shutdown).
- `BusReceiver` (every other interface, or where recvmmsg is missing): python-can's own
  `bus.recv`, one frame per call, the kernel's drop counter read with SO_MEMINFO (a system call:
  the caller reads it seldom).
"""

from __future__ import annotations

import ctypes
import errno
import math
import os
import socket
import struct

import can

SO_MEMINFO = 55      # linux/socket.h: u32[9] socket memory info; index 8 (SK_MEMINFO_DROPS) counts drops
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
SO_TIMESTAMPNS = 35  # asm-generic/socket.h (SO_TIMESTAMPNS_OLD): what python-can's socketcan bus turns on
MSG_WAITFORONE = 0x10000
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
CANFD_BRS, CANFD_ESI = 0x01, 0x02
CANFD_MTU = 72
_SLOT = CANFD_MTU                     # one frame's buffer: a CAN FD frame, the largest a raw socket gives
_CMSG_HEAD = struct.Struct("@Nii")    # struct cmsghdr: cmsg_len (size_t), cmsg_level, cmsg_type
_CMSG_ALIGN = ctypes.sizeof(ctypes.c_size_t)
_TIMESPEC = struct.Struct("@ll")      # struct timespec: tv_sec, tv_nsec
_U32 = struct.Struct("@I")
_CONTROL = 2 * _CMSG_HEAD.size + _TIMESPEC.size + 8   # CMSG_SPACE(timespec) + CMSG_SPACE(u32)


def kernel_drops(bus: can.BusABC) -> int | None:
    """Frames the kernel dropped on this bus's socket (receive buffer full), or None where it cannot tell."""
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return None
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, 36)
    except OSError:
        return None
    if len(raw) < 36:
        return None
    return struct.unpack("9I", raw[:36])[8]


class BusReceiver:
    """python-can's recv: one frame per call (any interface; the reference the batch reader is held to)."""

    kind = "python-can recv"

    def __init__(self, bus: can.BusABC):
        self.bus = bus

    def receive(self, timeout_s: float) -> list[can.Message]:
        msg = self.bus.recv(timeout=timeout_s)
        return [] if msg is None else [msg]

    def kernel_drops(self) -> int | None:
        return kernel_drops(self.bus)


class _IoVec(ctypes.Structure):
    _fields_ = [("iov_base", ctypes.c_void_p), ("iov_len", ctypes.c_size_t)]


class _MsgHdr(ctypes.Structure):
    _fields_ = [("msg_name", ctypes.c_void_p), ("msg_namelen", ctypes.c_uint32),
                ("msg_iov", ctypes.POINTER(_IoVec)), ("msg_iovlen", ctypes.c_size_t),
                ("msg_control", ctypes.c_void_p), ("msg_controllen", ctypes.c_size_t),
                ("msg_flags", ctypes.c_int)]


class _MMsgHdr(ctypes.Structure):
    _fields_ = [("msg_hdr", _MsgHdr), ("msg_len", ctypes.c_uint)]


def _libc_recvmmsg():
    """libc's recvmmsg through ctypes (it releases the GIL while it waits), or None where there is none."""
    if not hasattr(socket, "AF_CAN"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)   # the process's own symbols, libc's among them
        fn = libc.recvmmsg
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.POINTER(_MMsgHdr), ctypes.c_uint, ctypes.c_int, ctypes.c_void_p]
    fn.restype = ctypes.c_int
    return fn


try:
    from can.interfaces.socketcan.socketcan import dissect_can_frame
    _RECVMMSG = _libc_recvmmsg()
except ImportError:      # python-can's socketcan module is Linux-only
    dissect_can_frame = None
    _RECVMMSG = None


def parse_control(buf: memoryview, offset: int, length: int) -> tuple[float, int | None]:
    """(kernel receive timestamp, socket drop counter or None) from one frame's ancillary data.

    Walks the cmsghdr records as CMSG_NXTHDR does: each starts at an offset aligned to size_t.
    The timestamp is python-can's: seconds + nanoseconds * 1e-9. None for the counter when the
    kernel attached none (it does so only once the count is non-zero); NaN for a missing
    timestamp (the pipeline counts it as timestamp_invalid; the frame is still logged).
    """
    ts, drops = math.nan, None
    end = offset + length
    while offset + _CMSG_HEAD.size <= end:
        clen, level, kind = _CMSG_HEAD.unpack_from(buf, offset)
        if clen < _CMSG_HEAD.size:
            break
        if level == socket.SOL_SOCKET:
            if kind == SO_TIMESTAMPNS:
                sec, ns = _TIMESPEC.unpack_from(buf, offset + _CMSG_HEAD.size)
                ts = sec + ns * 1e-9
            elif kind == SO_RXQ_OVFL:
                drops = _U32.unpack_from(buf, offset + _CMSG_HEAD.size)[0]
        offset += (clen + _CMSG_ALIGN - 1) & ~(_CMSG_ALIGN - 1)
    return ts, drops


def message_from_frame(cf: bytes, timestamp: float, msg_flags: int, channel) -> can.Message:
    """The can.Message python-can's socketcan `capture_message` makes of a raw frame (same rules)."""
    can_id, dlc, flags, data = dissect_can_frame(cf)
    ext = bool(can_id & CAN_EFF_FLAG)
    return can.Message(
        timestamp=timestamp, channel=channel,
        arbitration_id=can_id & (0x1FFFFFFF if ext else 0x7FF), is_extended_id=ext,
        is_remote_frame=bool(can_id & CAN_RTR_FLAG), is_error_frame=bool(can_id & CAN_ERR_FLAG),
        is_fd=len(cf) == CANFD_MTU, is_rx=not msg_flags & socket.MSG_DONTROUTE,
        bitrate_switch=bool(flags & CANFD_BRS), error_state_indicator=bool(flags & CANFD_ESI),
        dlc=dlc, data=data)


class BatchReceiver:
    """recvmmsg(2) on a python-can socketcan bus's socket: every queued frame in one system call."""

    kind = "recvmmsg"

    def __init__(self, bus: can.BusABC, batch: int = 64):
        self.bus = bus
        self.sock: socket.socket = bus.socket
        self.channel = bus.channel
        self.batch = batch
        self.drops = 0                  # the socket's drop counter as the latest frame carried it
        self._timeout = None
        self._frames = ctypes.create_string_buffer(batch * _SLOT)
        self._control = ctypes.create_string_buffer(batch * _CONTROL)
        self._fview = memoryview(self._frames).cast("B")
        self._cview = memoryview(self._control).cast("B")
        self._iov = (_IoVec * batch)()
        self._hdrs = (_MMsgHdr * batch)()
        base_f, base_c = ctypes.addressof(self._frames), ctypes.addressof(self._control)
        for i in range(batch):
            self._iov[i].iov_base, self._iov[i].iov_len = base_f + i * _SLOT, _SLOT
            h = self._hdrs[i].msg_hdr
            h.msg_iov, h.msg_iovlen = ctypes.pointer(self._iov[i]), 1
            h.msg_control, h.msg_controllen = base_c + i * _CONTROL, _CONTROL
        self._used = 0                  # headers the last call filled (their lengths are reset before the next)
        self.sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)

    @classmethod
    def usable(cls, bus: can.BusABC) -> bool:
        """A socketcan bus bound to one channel, with a blocking socket, on a libc with recvmmsg."""
        sock = getattr(bus, "socket", None)
        return (_RECVMMSG is not None and isinstance(sock, socket.socket) and sock.family == socket.AF_CAN
                and bool(getattr(bus, "channel", "")) and sock.gettimeout() is None)

    def _set_timeout(self, timeout_s: float) -> None:
        usec = max(1, round(timeout_s * 1e6))     # (a zero SO_RCVTIMEO would mean: wait for ever)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO,
                             struct.pack("@ll", usec // 1_000_000, usec % 1_000_000))
        self._timeout = timeout_s

    def receive(self, timeout_s: float) -> list[can.Message]:
        """The frames queued now, waiting up to timeout_s for the first; [] on time-out or a signal."""
        if timeout_s != self._timeout:
            self._set_timeout(timeout_s)
        hdrs = self._hdrs
        for i in range(self._used):                  # the kernel wrote each used header's control length
            hdrs[i].msg_hdr.msg_controllen = _CONTROL
        self._used = 0
        n = _RECVMMSG(self.sock.fileno(), hdrs, self.batch, MSG_WAITFORONE, None)
        if n < 0:
            err = ctypes.get_errno()
            if err in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR):
                return []
            raise can.CanOperationError(f"Failed to receive: {os.strerror(err)}", err)
        self._used = n
        return [self._message(i) for i in range(n)]

    def _message(self, i: int) -> can.Message:
        mm = self._hdrs[i]
        hdr = mm.msg_hdr
        off = i * _SLOT
        cf = bytes(self._fview[off:off + mm.msg_len])
        ts, drops = parse_control(self._cview, i * _CONTROL, hdr.msg_controllen)
        if drops is not None:
            self.drops = drops
        return message_from_frame(cf, ts, hdr.msg_flags, self.channel)

    def kernel_drops(self) -> int | None:
        """The drop counter the latest frame carried (no system call)."""
        return self.drops


def open_receiver(bus: can.BusABC, batch: int = 64):
    """A BatchReceiver where the bus allows one, else python-can's recv (BusReceiver)."""
    if batch > 1 and BatchReceiver.usable(bus):
        try:
            return BatchReceiver(bus, batch)
        except OSError:
            pass
    return BusReceiver(bus)
