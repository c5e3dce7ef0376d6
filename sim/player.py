"""Replay recorded CAN traffic onto a bus with accurate timing (`apugw play`).

Functional core (no I/O, testable with data):

- `FrameSelection`  which recorded frames are played (direction, id filter, channel map).
- `PlaybackSchedule` when each frame is due, as an offset from the start of playback.
- `LatenessStats`   how late each frame went out against that schedule.

Imperative shell (the bus and the clock at the edge):

- `Pacer`           waits for an absolute time on `time.perf_counter`.
- `play()`          reads frames, asks the core, sends on python-can buses.

The schedule is absolute: frame k is due at

    T_k = T_start + (t_k - t_0 - C_k) / speed + P_k

where t_k is its recorded timestamp, C_k the recorded time cut so far by `skip`
(each gap g = t_k - t_(k-1) longer than S contributes g - S), and P_k the offset of
the pass (loop) it belongs to. Lateness is measured against T_k, never against the
previous frame, so waiting errors do not accumulate (python-can's MessageSync
sleeps relative to "now" and loses them).
"""

from __future__ import annotations

import io
import math
import time
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Mapping, Sequence

import can

from gateway.errors import UsageError

try:  # the recording engineer's reader: .mcap .log .asc .blf .trc .csv with per-line problems
    from gateway.recording.logfiles import FileProblem, read_frames as _recording_read_frames
except ImportError:  # not landed yet: its MCAP reader plus python-can's LogReader behind the same interface
    _recording_read_frames = None
    from gateway.recording.reader import FileProblem, iter_frames as _mcap_frames

SUFFIXES = (".mcap", ".log", ".asc", ".blf", ".trc", ".csv")


# ----------------------------------------------------------------------------- core: selection

def parse_can_id(text: str) -> int:
    """A CAN id given in hex (`140`, `0x140`, `18FECA80`); UsageError otherwise."""
    t = text.strip().lower()
    t = t[2:] if t.startswith("0x") else t
    try:
        value = int(t, 16)
    except ValueError:
        raise UsageError(f"CAN id {text!r}: not a hex number (e.g. 140 or 0x18FECA80)") from None
    if not 0 <= value <= 0x1FFFFFFF:
        raise UsageError(f"CAN id {text!r}: outside 0..1FFFFFFF")
    return value


def parse_channel_map(items: Sequence[str]) -> dict[str, str]:
    """`SRC=DST` pairs -> {SRC: DST}; UsageError on a malformed or repeated SRC."""
    out: dict[str, str] = {}
    for item in items:
        if "=" not in item:
            raise UsageError(f"--map {item!r}: expected SRC=DST (recorded channel = bus channel), e.g. can0=vcan0")
        src, dst = (s.strip() for s in item.split("=", 1))
        if not src or not dst:
            raise UsageError(f"--map {item!r}: both SRC and DST must be given")
        if src in out:
            raise UsageError(f"--map {item!r}: channel {src!r} is mapped twice")
        out[src] = dst
    return out


@dataclass(frozen=True)
class FrameSelection:
    """Which recorded frames are played, and onto which destination channel.

    - direction: only frames recorded as received (`is_rx`) when `rx_only`; `--all` plays tx too.
    - ids: if given, only these arbitration ids; exclude_ids are never played.
    - channel_map: if given, only frames whose recorded channel (as text) is a key are played,
      each onto the bus channel it maps to (canplayer's `dst=src` assignments); else every frame
      goes to the default bus (destination None).
    """

    rx_only: bool = True
    ids: frozenset[int] | None = None
    exclude_ids: frozenset[int] = frozenset()
    channel_map: Mapping[str, str] | None = None

    def route(self, msg: can.Message) -> tuple[str | None, str | None]:
        """(reason it is not played or None, destination channel or None for the default bus)."""
        if self.rx_only and not msg.is_rx:
            return "tx", None
        if self.ids is not None and msg.arbitration_id not in self.ids:
            return "id", None
        if msg.arbitration_id in self.exclude_ids:
            return "id", None
        if self.channel_map is not None:
            dst = self.channel_map.get(str(msg.channel))
            if dst is None:
                return "channel", None
            return None, dst
        return None, None


def outgoing(msg: can.Message, channel: str | None) -> can.Message:
    """The frame to send: the recorded one's content, no recorded timestamp or direction."""
    return can.Message(
        arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame,
        dlc=msg.dlc, data=msg.data, is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch,
        error_state_indicator=msg.error_state_indicator, channel=channel, check=False,
    )


# ----------------------------------------------------------------------------- core: schedule

class PlaybackSchedule:
    """Offsets (s from the start of playback) at which recorded frames are due.

    offset_k = R_k / speed, with R_0 = 0 and R_k = R_(k-1) + min(g_k, S), g_k = t_k - t_(k-1)
    (a negative gap, timestamps running backwards, counts as 0 and is counted in `backwards`).
    A new pass (`--loop`) continues one mean inter-frame gap after the last frame of the
    previous one, so a periodic recording loops without a hole or a burst.
    """

    def __init__(self, speed: float = 1.0, skip: float | None = None):
        if not (speed > 0 and math.isfinite(speed)):
            raise UsageError(f"--speed {speed}: must be a positive number (2 = twice as fast)")
        if skip is not None and not skip >= 0:
            raise UsageError(f"--skip {skip}: must be >= 0 seconds")
        self.speed = float(speed)
        self.skip = skip
        self.recorded_offset = 0.0   # R of the last frame, recorded seconds after cuts
        self.cut_s = 0.0             # recorded time removed by skip
        self.backwards = 0           # gaps < 0 seen
        self._t_prev: float | None = None
        self._pass_gap: float | None = None
        self._gaps_sum = 0.0
        self._gaps_n = 0
        self._first = True

    def offset(self, t: float) -> float:
        """Offset of the frame recorded at `t` (frames must be fed in file order)."""
        if self._t_prev is None:
            if self._first:
                self._first = False
                r = 0.0
            else:
                r = self.recorded_offset + (self._pass_gap or 0.0)
        else:
            gap = t - self._t_prev
            if gap < 0:
                self.backwards += 1
                gap = 0.0
            self._gaps_sum += gap
            self._gaps_n += 1
            if self.skip is not None and gap > self.skip:
                self.cut_s += gap - self.skip
                gap = self.skip
            r = self.recorded_offset + gap
        self._t_prev = t
        self.recorded_offset = r
        return r / self.speed

    def new_pass(self) -> None:
        """The next frame starts another pass over the file."""
        mean_gap = self._gaps_sum / self._gaps_n if self._gaps_n else 0.0
        if self.skip is not None:
            mean_gap = min(mean_gap, self.skip)
        self._pass_gap = mean_gap
        self._t_prev = None


def schedule_offsets(timestamps: Iterable[float], speed: float = 1.0, skip: float | None = None) -> list[float]:
    """The schedule of one pass as a list (convenience over PlaybackSchedule)."""
    s = PlaybackSchedule(speed, skip)
    return [s.offset(t) for t in timestamps]


# ----------------------------------------------------------------------------- core: lateness

@dataclass(frozen=True)
class LatenessSummary:
    n: int
    p50_ms: float
    p99_ms: float
    max_ms: float
    mean_ms: float

    def text(self) -> str:
        if self.n == 0:
            return "lateness vs schedule: no frames sent"
        return (f"lateness vs schedule: p50 {self.p50_ms:.3f} ms, p99 {self.p99_ms:.3f} ms, "
                f"max {self.max_ms:.3f} ms (mean {self.mean_ms:.3f} ms, {self.n} frames)")


class LatenessStats:
    """Lateness L_k = (time the frame was handed to the bus) - T_k, in seconds; early counts as 0."""

    def __init__(self) -> None:
        self._values = array("d")

    def add(self, lateness_s: float) -> None:
        self._values.append(lateness_s if lateness_s > 0 else 0.0)

    def __len__(self) -> int:
        return len(self._values)

    def summary(self) -> LatenessSummary:
        v = sorted(self._values)
        n = len(v)
        if n == 0:
            return LatenessSummary(0, math.nan, math.nan, math.nan, math.nan)
        return LatenessSummary(n, _percentile(v, 50) * 1e3, _percentile(v, 99) * 1e3, v[-1] * 1e3,
                               sum(v) / n * 1e3)


def _percentile(sorted_values: Sequence[float], q: float) -> float:
    """Linear-interpolated percentile (numpy's default method) of sorted values."""
    pos = (len(sorted_values) - 1) * q / 100.0
    lo = int(math.floor(pos))
    hi = min(lo + 1, len(sorted_values) - 1)
    return sorted_values[lo] + (sorted_values[hi] - sorted_values[lo]) * (pos - lo)


# ----------------------------------------------------------------------------- edge: reading files

def read_frames(path: str | Path, problems: list) -> Iterator[can.Message]:
    """Frames of a recording in file order; unreadable lines go to `problems` (FileProblem).

    Uses gateway.recording.logfiles.read_frames when it exists; until then python-can's
    LogReader (whole file; candump .log line by line so a bad line is named and skipped).
    A file that cannot be opened, or in which nothing is readable -> UsageError naming it.
    """
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"{p}: no such file (give a recording: {' '.join(SUFFIXES)})")
    if _recording_read_frames is not None:
        yield from _recording_read_frames(p, problems)
        return
    yield from _logreader_frames(p, problems)


def _logreader_frames(p: Path, problems: list) -> Iterator[can.Message]:
    suffix = p.suffix.lower()
    if suffix not in SUFFIXES:
        raise UsageError(f"{p}: unknown recording format {suffix!r}; known: {' '.join(SUFFIXES)}")
    n = 0
    if suffix == ".mcap":
        for m, _direction in _mcap_frames(p, problems):  # is_rx is set from the recorded direction
            n += 1
            yield m
    elif suffix == ".log":
        with open(p, encoding="utf-8", errors="replace") as fh:
            for lineno, line in enumerate(fh, 1):
                if not line.strip():
                    continue
                try:
                    msgs = list(can.CanutilsLogReader(io.StringIO(line)))
                except Exception as exc:  # python-can raises ValueError/IndexError/...: all mean "bad line"
                    problems.append(FileProblem(str(p), lineno, line.rstrip("\n")[:200], f"{type(exc).__name__}: {exc}"))
                    continue
                for m in msgs:
                    n += 1
                    yield m
    else:
        try:
            reader = can.LogReader(str(p))
        except Exception as exc:
            raise UsageError(f"{p}: cannot read as {suffix}: {exc}") from exc
        try:
            for m in reader:
                n += 1
                yield m
        except Exception as exc:
            if n == 0:
                raise UsageError(f"{p}: cannot read as {suffix}: {exc}") from exc
            problems.append(FileProblem(str(p), None, "", f"reading stopped after {n} frames: {exc}"))
        finally:
            reader.stop()
    if n == 0:
        what = (f"{len(problems)} unreadable lines; first: {problems[0]}" if problems
                else "no frames in it")
        raise UsageError(f"{p}: nothing to play ({what})")


# ----------------------------------------------------------------------------- edge: the clock

class Pacer:
    """Wait until an absolute time: sleep to `spin_s` before it, then busy-wait (perf_counter).

    time.sleep overshoots by 50-150 us (more under load or in a VM); spinning the last half
    millisecond trades a little CPU for a schedule met to a few microseconds.
    """

    def __init__(self, clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep, spin_s: float = 0.0005):
        self.clock = clock
        self.sleep = sleep
        self.spin_s = spin_s
        self.start = clock()

    def wait_until(self, offset: float) -> float:
        """Return once clock() >= start + offset; returns the due time (absolute)."""
        due = self.start + offset
        remaining = due - self.clock()
        if remaining > self.spin_s:
            self.sleep(remaining - self.spin_s)
        while self.clock() < due:
            pass
        return due


# ----------------------------------------------------------------------------- shell: playing

@dataclass
class PlayResult:
    read: int = 0
    sent: int = 0
    skipped: dict[str, int] = field(default_factory=lambda: {"tx": 0, "id": 0, "channel": 0})
    send_errors: int = 0
    passes: int = 0
    problems: list = field(default_factory=list)
    channels_seen: set[str] = field(default_factory=set)
    lateness: LatenessSummary | None = None
    wall_s: float = 0.0
    backwards: int = 0
    cut_s: float = 0.0
    interrupted: bool = False


def play(path: str | Path, open_bus: Callable[[str | None], can.BusABC], selection: FrameSelection,
         schedule: PlaybackSchedule, loops: int = 1, pacer_factory: Callable[[], Pacer] = Pacer,
         on_problem: Callable[[object], None] | None = None,
         on_send_error: Callable[[can.Message, Exception], None] | None = None) -> PlayResult:
    """Play `path` `loops` times (0 = until interrupted) onto buses opened by `open_bus(dst)`.

    `open_bus(None)` is the default bus; `open_bus("vcan1")` one for a `--map` destination.
    The file is read (and its errors raised) before any bus is opened.
    """
    if loops < 0:
        raise UsageError(f"--loop {loops}: must be >= 0 (0 = forever)")
    res = PlayResult()
    buses: dict[str | None, can.BusABC] = {}
    stats = LatenessStats()
    pacer: Pacer | None = None
    try:
        pass_no = 0
        first_pass_problems: list = []
        while loops == 0 or pass_no < loops:
            frames = read_frames(path, res.problems)
            seen_problems = len(res.problems)
            if pass_no > 0:
                schedule.new_pass()
            for msg in frames:
                if on_problem is not None and len(res.problems) > seen_problems and pass_no == 0:
                    for pr in res.problems[seen_problems:]:
                        on_problem(pr)
                seen_problems = len(res.problems)
                res.read += 1
                if pass_no == 0:
                    res.channels_seen.add(str(msg.channel))
                reason, dst = selection.route(msg)
                if reason is not None:
                    res.skipped[reason] += 1
                    continue
                off = schedule.offset(msg.timestamp)
                bus = buses.get(dst)
                if bus is None:
                    bus = buses[dst] = open_bus(dst)
                frame = outgoing(msg, dst)   # all work before the wait, only send() after it
                if pacer is None:
                    pacer = pacer_factory()  # the clock starts at the first frame, buses open
                due = pacer.wait_until(off)
                try:
                    bus.send(frame)
                except can.CanError as exc:
                    res.send_errors += 1
                    if on_send_error is not None:
                        on_send_error(msg, exc)
                    continue
                stats.add(pacer.clock() - due)
                res.sent += 1
            if on_problem is not None and pass_no == 0:
                for pr in res.problems[seen_problems:]:
                    on_problem(pr)
            pass_no += 1
            res.passes = pass_no
            if pass_no == 1:
                # later passes re-read the same lines: report each problem once
                first_pass_problems = list(res.problems)
            res.problems[:] = first_pass_problems
    except KeyboardInterrupt:  # Ctrl-C ends playback; the summary of what was sent still counts
        res.interrupted = True
    finally:
        for bus in buses.values():
            bus.shutdown()
    res.lateness = stats.summary()
    res.wall_s = (pacer.clock() - pacer.start) if pacer is not None else 0.0
    res.backwards = schedule.backwards
    res.cut_s = schedule.cut_s
    return res
