"""Replay: a recorded file through the pipeline, as fast as the CPU allows (or at recorded speed)."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

from gateway.pipeline import Pipeline
from gateway.stages import ShellState
from gateway.recording.logfiles import read_frames


@dataclass
class ReplayResult:
    frames: int = 0
    wall_s: float = 0.0
    first_t: float | None = None
    last_t: float | None = None
    problems: list = field(default_factory=list)
    skipped_tx: int = 0


class _Progress:
    """A one-line progress report on stderr (only when stderr is a terminal or forced)."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self.last = 0.0

    def update(self, frames: int, t: float | None, force: bool = False):
        if not self.enabled:
            return
        now = time.monotonic()
        if force or now - self.last > 0.25:
            self.last = now
            ts = "" if t is None else f", log time {t:.1f} s"
            sys.stderr.write(f"\r  replay: {frames:,} frames{ts}   ")
            sys.stderr.flush()

    def done(self):
        if self.enabled:
            sys.stderr.write("\n")


def replay_file(path, pipeline: Pipeline, *, realtime: bool = False, progress: bool | None = None,
                include_tx: bool = False, speed: float | None = None,
                shell: ShellState | None = None) -> ReplayResult:
    """Feed every received frame of `path` to `pipeline` in file order.

    `speed` X paces the frames at X times their recorded timing (`realtime` is speed 1); None or 0:
    as fast as the CPU allows.

    Frames that the file records as transmitted by a gateway (direction tx in an
    MCAP log) are not fed unless `include_tx`: they are the recorded gateway's
    own output, and feeding them would show up as id clashes. `shell`: the shell's state (its
    log), handed to the pipeline with every frame.
    """
    shell = shell if shell is not None else ShellState()
    res = ReplayResult()
    prog = _Progress(sys.stderr.isatty() if progress is None else progress)
    wall0 = time.perf_counter()
    t_first = None
    speed = speed or (1.0 if realtime else None)
    for msg in read_frames(path, res.problems):
        if not include_tx and getattr(msg, "is_rx", True) is False:
            res.skipped_tx += 1
            continue
        if speed:
            if t_first is None:
                t_first = msg.timestamp
            delay = (msg.timestamp - t_first) / speed - (time.perf_counter() - wall0)
            if delay > 0:
                time.sleep(delay)
        if res.first_t is None:
            res.first_t = msg.timestamp
        res.last_t = msg.timestamp
        pipeline.on_frame(msg, shell)
        res.frames += 1
        if res.frames % 4096 == 0:
            prog.update(res.frames, msg.timestamp - (res.first_t or 0))
    pipeline.finish(shell)
    prog.update(res.frames, None if res.last_t is None else res.last_t - (res.first_t or 0), force=True)
    prog.done()
    res.wall_s = time.perf_counter() - wall0
    return res
