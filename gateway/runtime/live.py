"""The live gateway: a python-can bus, the pipeline, the log, until stopped.

The loop is single-threaded: receive what is queued (in batches where the bus allows,
gateway.runtime.receive) with a short timeout, hand each frame (or, when the bus is quiet,
the passing of time) to the pipeline, send what it returns. SIGINT and SIGTERM set a
flag; the loop ends and the log is closed properly. A bus that fails (interface
down, bus-off, socket error) is reported as COMM_FAULT through the pipeline's
comm supervision, logged as a gap event, and reopened with exponential backoff.
It fails when a receive raises, or when a transmit finds the interface gone
(ENETDOWN, ENODEV, ENXIO: the kernel tells the first call on the socket, which
may be a send); a full transmit queue (ENOBUFS) is counted, not a failure.
"""

from __future__ import annotations

import contextlib
import errno
import signal
import socket
import time
from dataclasses import dataclass
from typing import Callable

import can

from gateway.pipeline import Pipeline
from gateway.stages import ShellState
from gateway.runtime.receive import SO_MEMINFO, kernel_drops, open_receiver  # noqa: F401 (SO_MEMINFO: re-exported)



@dataclass
class LiveResult:
    frames: int = 0
    sent: int = 0
    reconnects: int = 0
    wall_s: float = 0.0
    kernel_drops: int | None = None
    tx_errors: int = 0        # transmits that failed (counted in the shell's state as they happen)
    receiver: str = ""        # how frames were received: "recvmmsg" (batches) or "python-can recv"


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

    The kernel's count of frames dropped for a full buffer comes with the frames (SO_RXQ_OVFL, see
    gateway.runtime.receive) where the batch reader is used, else it is read with SO_MEMINFO.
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


def run_live(open_bus: Callable[[], can.BusABC], pipeline: Pipeline, stop: StopFlag, *,
             clock: Callable[[], float] = time.time, tick_s: float = 0.02, max_backoff_s: float = 5.0,
             on_idle: Callable[[], None] | None = None, duration_s: float | None = None,
             batch: int = 64, shell: ShellState | None = None) -> LiveResult:
    """Run until `stop.stop` (or `duration_s` of wall time). `clock` must be the clock of the bus's timestamps.

    batch: frames taken per receive where the bus allows it (gateway.runtime.receive); 1 gives
    python-can's recv, one frame per call. shell: the shell's state (its log; the loop counts the
    kernel's drops and the transmit errors into it), handed to the pipeline with every call.
    """
    return LiveLoop(open_bus, pipeline, stop, clock=clock, tick_s=tick_s, max_backoff_s=max_backoff_s,
                    on_idle=on_idle, duration_s=duration_s, batch=batch, shell=shell).run()


class LiveLoop:
    """The receive-process-transmit loop of run_live.

    Time passes as the frames say while they come: the pipeline schedules its periodic work at
    each frame's time in on_frame. `clock` is read only after the bus was quiet for tick_s, to
    notice a silent ECU; the host's clock is never handed to the pipeline while frames stamped
    earlier may still wait in the socket (it counted them as timestamp_backwards). The system calls
    are per batch of received frames, not per frame: the receive and one monotonic clock read
    (for duration_s and the drop counter, which is refreshed at most every 0.5 s).
    """

    DROPS_PERIOD_S = 0.5

    def __init__(self, open_bus, pipeline: Pipeline, stop: StopFlag, *, clock, tick_s, max_backoff_s,
                 on_idle, duration_s, batch, shell=None):
        self.open_bus, self.pipeline, self.stop, self.clock = open_bus, pipeline, stop, clock
        self.tick_s, self.max_backoff_s, self.on_idle, self.duration_s = tick_s, max_backoff_s, on_idle, duration_s
        self.batch = batch
        self.shell = shell if shell is not None else ShellState()
        self.res = LiveResult()
        self.tx_lost = False          # the bus was lost and no transmit has succeeded since
        self.drops_base = 0           # drops of the sockets closed by reconnects

    def _attach(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.receiver = open_receiver(bus, self.batch)
        self.res.receiver = self.receiver.kind

    def _update_drops(self, d: int | None) -> None:
        if d is not None:
            self.shell.kernel_drops = self.drops_base + d     # (a new socket counts from 0)
            self.res.kernel_drops = self.shell.kernel_drops

    def run(self) -> LiveResult:
        wall0 = time.monotonic()
        self._attach(self.open_bus())
        next_drops = wall0 + self.DROPS_PERIOD_S
        pipeline = self.pipeline
        try:
            while not self.stop.stop:
                mono = time.monotonic()
                if self.duration_s is not None and mono - wall0 >= self.duration_s:
                    break
                try:
                    frames = self.receiver.receive(self.tick_s)
                except (can.CanError, OSError) as exc:
                    if not self._reconnect("receive", exc):
                        break
                    continue
                if mono >= next_drops:
                    self._update_drops(self.receiver.kernel_drops())
                    next_drops = mono + self.DROPS_PERIOD_S
                if not frames:
                    lost = self._transmit(pipeline.tick(self.clock(), self.shell))
                    if self.on_idle:
                        self.on_idle()
                else:
                    lost = self._process(frames)
                # The kernel reports an interface going down once per socket, to the first call on it: when
                # that is a send, the next receive sees nothing wrong, so the send's failure is the bus's
                if lost is not None and not self._reconnect("transmit", lost):
                    break
        finally:
            self._close()
        self.res.wall_s = time.monotonic() - wall0
        self.res.tx_errors = self.shell.tx_errors
        return self.res

    def _process(self, frames: list[can.Message]) -> Exception | None:
        """A batch of received frames through the pipeline, the log's lock held once for all of them."""
        self.res.frames += len(frames)
        lost = None
        held = getattr(self.shell.log, "held", None)
        with held() if held is not None else contextlib.nullcontext():
            for msg in frames:
                out = self.pipeline.on_frame(msg, self.shell)
                if out and (exc := self._transmit(out)) is not None and lost is None:
                    lost = exc            # the rest of the batch is still processed and logged;
                    self.tx_lost = True   # its transmit errors are only counted
        return lost

    def _close(self) -> None:
        exact = kernel_drops(self.bus)            # the final count, exact (one system call)
        self._update_drops(exact if exact is not None else self.receiver.kernel_drops())
        try:
            self.bus.shutdown()
        except Exception:
            pass
        self.pipeline.finish(self.shell)

    def _transmit(self, out: list[can.Message]) -> Exception | None:
        """Send the pipeline's frames; the error that says the interface is gone, else None."""
        for f in out:
            try:
                self.bus.send(f)
                self.res.sent += 1
                self.tx_lost = False
            except (can.CanError, OSError) as exc:
                self.shell.tx_errors += 1
                if not self.tx_lost and _interface_down(exc):
                    return exc
        return None

    def _reconnect(self, what: str, exc: Exception) -> bool:
        """The bus failed: log it, reopen it (with backoff); False when stopped meanwhile."""
        self.tx_lost = True       # while the interface stays down, its transmit errors are only counted
        self.pipeline.event(self.clock(), "bus_error", f"{what} failed: {exc}; reconnecting")
        self.res.reconnects += 1
        self.drops_base = self.shell.kernel_drops
        bus = _reopen(self.bus, self.open_bus, lambda now: self.pipeline.tick(now, self.shell), self.pipeline.event,
                      self.stop, self.clock, 0.1, self.max_backoff_s)
        if bus is None:
            return False
        self._attach(bus)
        return True


_DOWN_ERRNOS = (errno.ENETDOWN, errno.ENODEV, errno.ENXIO)


def _interface_down(exc: Exception) -> bool:
    """A transmit error that means the interface is gone (not a full transmit queue, ENOBUFS: that
    one is counted and the bus kept). python-can puts the errno in CanError.error_code."""
    code = getattr(exc, "error_code", None)
    if code is None:
        code = getattr(exc, "errno", None)
    return code in _DOWN_ERRNOS


def _reopen(bus, open_bus, tick, event, stop, clock, backoff, max_backoff_s):
    try:
        bus.shutdown()
    except Exception:
        pass
    t_lost = clock()
    while not stop.stop:
        time.sleep(backoff)
        tick(clock())  # COMM_FAULT shows while the bus is gone
        try:
            new = open_bus()
        except Exception as exc:
            backoff = min(max_backoff_s, backoff * 2)
            event(clock(), "bus_reopen_failed", f"{exc}; next try in {backoff:.1f} s")
            continue
        event(clock(), "bus_gap", f"bus back after {clock() - t_lost:.2f} s")
        return new
    return None
