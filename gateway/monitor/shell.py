"""The imperative shell of `apugw monitor`: read the bus into a MonitorState, show it.

Three ways to show it: curses (a terminal, refreshed 4 times a second, `q` quits), a plain
snapshot printed every `interval_s` (stdout not a terminal), or one snapshot after
`once_s` seconds of listening (scripts, tests).
"""

from __future__ import annotations

import shutil
import sys
import time
from typing import Callable, TextIO

import can

from gateway.monitor.state import MonitorState


def drain(bus: can.BusABC, state: MonitorState, until: float, clock: Callable[[], float] = time.monotonic) -> int:
    """Feed every frame that arrives before clock() reaches `until` into state; returns the count."""
    n = 0
    while True:
        left = until - clock()
        if left <= 0:
            return n
        msg = bus.recv(timeout=min(left, 0.1))
        if msg is not None:
            state.update(msg)
            n += 1


def _width(out: TextIO) -> int:
    return shutil.get_terminal_size((100, 40)).columns if out.isatty() else 100


def run_once(bus: can.BusABC, state: MonitorState, seconds: float, out: TextIO = sys.stdout) -> None:
    """Listen for `seconds`, then print one snapshot."""
    drain(bus, state, time.monotonic() + seconds)
    out.write("\n".join(state.render(_width(out))) + "\n")
    out.flush()


def run_plain(bus: can.BusABC, state: MonitorState, interval_s: float = 1.0, out: TextIO = sys.stdout) -> None:
    """Print a snapshot every interval_s until interrupted."""
    while True:
        drain(bus, state, time.monotonic() + interval_s)
        out.write("\n".join(state.render(_width(out))) + "\n\n")
        out.flush()


def run_curses(bus: can.BusABC, state: MonitorState, refresh_s: float = 0.25) -> None:
    """Full-screen view; `q` or Ctrl-C quits."""
    import curses

    def loop(scr) -> None:
        curses.curs_set(0)
        scr.nodelay(True)
        while True:
            drain(bus, state, time.monotonic() + refresh_s)
            rows, cols = scr.getmaxyx()
            scr.erase()
            lines = state.render(cols - 1)
            shown = lines[: max(0, rows - 2)]
            hint = "q: quit" + (f"   ({len(lines) - len(shown)} more lines: enlarge the terminal)"
                                if len(shown) < len(lines) else "")
            try:
                for i, line in enumerate(shown):
                    scr.addnstr(i, 0, line, cols - 1, curses.A_BOLD if line.startswith("--") else 0)
                scr.addnstr(rows - 1, 0, hint, cols - 1, curses.A_REVERSE)  # always visible
            except curses.error:
                pass  # a terminal too small to hold even that
            scr.refresh()
            ch = scr.getch()
            if ch in (ord("q"), ord("Q"), 27):
                return

    curses.wrapper(loop)
