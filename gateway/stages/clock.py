"""FrameClock: the pipeline's clock is frame time; which frame timestamps it can use."""

from __future__ import annotations

import math

_NEG_INF = -math.inf


class FrameClock:
    """Frame time, from the timestamps of the frames that arrive (and the live shell's ticks).

    Rules (per frame, timestamp t, `now` the clock, `frame_t` the latest frame time):

    - t not finite: the frame is kept and checked but unusable for anything timed
      (`timestamp_invalid`; the pipeline goes on at `now`);
    - |t - now| > max_gap_s: a jump of the time base. One frame stamped far off (a corrupted
      timestamp) must not move the clock for good: it is unusable (`timestamp_jump`, or
      `timestamp_backwards` when t < now). A new time base (the ECU restarted, logs concatenated)
      is believed when the next frame confirms it (within max_gap_s of the first): the clock
      restarts at t (`time_base`; the previous time is in `rebased_from`);
    - t more than 1 ms before frame_t: `timestamp_backwards`, the frame is still used (live, `now`
      may be a tick's host clock, ahead of frames stamped earlier still queued in the socket);
    - else frame_t and now move forward to t.
    """

    def __init__(self, max_gap_s: float) -> None:
        self.max_gap_s = max_gap_s
        self.now = _NEG_INF            # frame time (live ticks may move it ahead of the frames)
        self.frame_t = _NEG_INF        # the latest frame time
        self.rebased_from: float | None = None
        self._candidate: float | None = None   # the first frame of a possible new time base

    def accept(self, t: float) -> tuple[float, bool, str | None]:
        """A frame's timestamp -> (time to use, usable, problem kind or None); see the class rules."""
        now = self.now
        if not math.isfinite(t):
            return now, False, "timestamp_invalid"
        problem = None
        if now != _NEG_INF and abs(t - now) > self.max_gap_s:
            if self._candidate is None or abs(t - self._candidate) > self.max_gap_s:
                self._candidate = t
                return t, False, "timestamp_backwards" if t < now else "timestamp_jump"
            self.rebased_from = now
            self.now = self.frame_t = t
            problem = "time_base"
        self._candidate = None
        if t < self.frame_t - 1e-3:
            return t, True, "timestamp_backwards"
        if t > self.frame_t:
            self.frame_t = t
        if t > self.now:
            self.now = t
        return t, True, problem

    def advance(self, now: float) -> float:
        """Time passes with no frame (a live tick): the clock never goes back."""
        if now > self.now:
            self.now = now
        return self.now
