"""The live gateway: a python-can bus, the pipeline, the log, until stopped.

The loop is single-threaded: recv with a short timeout, hand the frame (or the
passing of time) to the pipeline, send what it returns. SIGINT and SIGTERM set a
flag; the loop ends and the log is closed properly. A bus that fails (interface
down, bus-off, socket error) is reported as COMM_FAULT through the pipeline's
comm supervision, logged as a gap event, and reopened with exponential backoff.
It fails when a receive raises, or when a transmit finds the interface gone
(ENETDOWN, ENODEV, ENXIO: the kernel tells the first call on the socket, which
may be a send); a full transmit queue (ENOBUFS) is counted, not a failure.
"""

from __future__ import annotations

import errno
import signal
import socket
import struct
import time
from dataclasses import dataclass
from typing import Callable

import can

from gateway.pipeline import Pipeline

SO_MEMINFO = 55   # linux/socket.h: u32[9] socket memory info; index 8 (SK_MEMINFO_DROPS) counts drops


@dataclass
class LiveResult:
    frames: int = 0
    sent: int = 0
    reconnects: int = 0
    wall_s: float = 0.0
    kernel_drops: int | None = None


class StopFlag:
    """Set by SIGINT/SIGTERM (or by a caller) to end the loop."""

    def __init__(self):
        self.stop = False
        self.signal: int | None = None

    def __call__(self, signum, frame):
        self.stop = True
        self.signal = signum

    def install(self):
        previous = {}
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                previous[s] = signal.signal(s, self)
            except ValueError:  # not the main thread (tests): the caller sets .stop
                pass
        return previous


def tune_socketcan(bus: can.BusABC, rcvbuf_bytes: int = 4 * 1024 * 1024) -> dict:
    """Enlarge a socketcan socket's receive buffer (8,000 frames/s for seconds, not the default ~35 ms).

    The kernel's count of frames dropped for a full buffer is read with `kernel_drops` (SO_MEMINFO),
    not with SO_RXQ_OVFL ancillary data: python-can's recvmsg asks for exactly one ancillary field.
    """
    info: dict = {}
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return info
    for opt in (getattr(socket, "SO_RCVBUFFORCE", 33), socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, rcvbuf_bytes)
            break
        except OSError:
            continue
    try:
        info["rcvbuf"] = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    except OSError:
        pass
    info["drops"] = kernel_drops(bus)
    return info


def kernel_drops(bus: can.BusABC) -> int | None:
    """Frames the kernel dropped on this socket (receive buffer full), or None where it cannot tell."""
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


def run_live(open_bus: Callable[[], can.BusABC], pipeline: Pipeline, stop: StopFlag, *,
             clock: Callable[[], float] = time.time, tick_s: float = 0.02, max_backoff_s: float = 5.0,
             on_idle: Callable[[], None] | None = None, duration_s: float | None = None) -> LiveResult:
    """Run until `stop.stop` (or `duration_s` of wall time). `clock` must be the clock of the bus's timestamps."""
    res = LiveResult()
    wall0 = time.monotonic()
    bus = open_bus()
    backoff = 0.1
    last_tick = clock()
    drops_base = 0            # drops of the sockets closed by reconnects
    drops0 = kernel_drops(bus) or 0
    next_drops = time.monotonic() + 0.5

    tx_lost = False           # the bus was lost and no transmit has succeeded since

    def reconnect(what: str, exc: Exception) -> bool:
        """The bus failed: log it, reopen it (with backoff); False when stopped meanwhile."""
        nonlocal bus, drops_base, drops0, tx_lost
        tx_lost = True            # while the interface stays down, its transmit errors are only counted
        pipeline.event(clock(), "bus_error", f"{what} failed: {exc}; reconnecting")
        res.reconnects += 1
        drops_base = pipeline.stats.dropped
        bus = _reopen(bus, open_bus, pipeline, stop, clock, backoff, max_backoff_s)
        if bus is None:
            return False
        drops0 = kernel_drops(bus) or 0
        return True

    try:
        while not stop.stop:
            if duration_s is not None and time.monotonic() - wall0 >= duration_s:
                break
            try:
                msg = bus.recv(timeout=tick_s)
            except (can.CanError, OSError) as exc:
                if not reconnect("receive", exc):
                    break
                continue
            if time.monotonic() >= next_drops:
                d = kernel_drops(bus)
                if d is not None:
                    pipeline.stats.dropped = drops_base + d - drops0
                    res.kernel_drops = pipeline.stats.dropped
                next_drops = time.monotonic() + 0.5
            if msg is None:
                out = pipeline.tick(clock())
                last_tick = clock()
                if on_idle:
                    on_idle()
            else:
                res.frames += 1
                out = pipeline.on_frame(msg)
                now = clock()
                if now - last_tick >= tick_s:
                    # frames keep coming but time must still pass for the periodic frames
                    out = out + pipeline.tick(now)
                    last_tick = now
            lost = None
            for f in out:
                try:
                    bus.send(f)
                    res.sent += 1
                    tx_lost = False
                except (can.CanError, OSError) as exc:
                    pipeline.stats.tx_errors += 1
                    if not tx_lost and _interface_down(exc):
                        lost = exc
                        break
            # The kernel reports an interface going down once per socket, to the first call on it: when
            # that is a send, the next receive sees nothing wrong, so the send's failure is the bus's
            if lost is not None and not reconnect("transmit", lost):
                break
    finally:
        try:
            bus.shutdown()
        except Exception:
            pass
        pipeline.finish()
    res.wall_s = time.monotonic() - wall0
    return res


_DOWN_ERRNOS = (errno.ENETDOWN, errno.ENODEV, errno.ENXIO)


def _interface_down(exc: Exception) -> bool:
    """A transmit error that means the interface is gone (not a full transmit queue, ENOBUFS: that
    one is counted and the bus kept). python-can puts the errno in CanError.error_code."""
    code = getattr(exc, "error_code", None)
    if code is None:
        code = getattr(exc, "errno", None)
    return code in _DOWN_ERRNOS


def _reopen(bus, open_bus, pipeline, stop, clock, backoff, max_backoff_s):
    try:
        bus.shutdown()
    except Exception:
        pass
    t_lost = clock()
    while not stop.stop:
        time.sleep(backoff)
        pipeline.tick(clock())  # COMM_FAULT shows while the bus is gone
        try:
            new = open_bus()
        except Exception as exc:
            backoff = min(max_backoff_s, backoff * 2)
            pipeline.event(clock(), "bus_reopen_failed", f"{exc}; next try in {backoff:.1f} s")
            continue
        pipeline.event(clock(), "bus_gap", f"bus back after {clock() - t_lost:.2f} s")
        return new
    return None
