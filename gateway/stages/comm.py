"""CommSupervisor: is the ECU's traffic complete and fresh?"""

from __future__ import annotations

import math

from gateway.codec.e2e import CounterMonitor

CHECK_EVERY_S = 0.01   # supervision between steps: every 10 ms of frame time, not per frame


class CommSupervisor:
    """ECU communication is ok at time t when every ECU message had a good frame within
    `silence_timeout_s` before t and no message's rolling counter repeated `stuck_limit` times in a
    row (a frozen ECU). Not ok until every message has been seen."""

    def __init__(self, ecu_names, counters: CounterMonitor, silence_timeout_s: float, stuck_limit: int) -> None:
        self.ecu_names = tuple(ecu_names)
        self.counters = counters
        self.silence_timeout_s = silence_timeout_s
        self.stuck_limit = stuck_limit
        self.last_good: dict[str, float] = {}
        self.ok = False
        self.next_check = -math.inf
        self.checked_t: float | None = None    # the time it last ran at

    def good_frame(self, name: str, t: float) -> None:
        self.last_good[name] = t

    def fresh(self, name: str, t: float) -> bool:
        g = self.last_good.get(name)
        return g is not None and t - g <= self.silence_timeout_s and not self.counters.stuck(name, self.stuck_limit)

    def check(self, t: float) -> bool | None:
        """Apply the rule at t: the new state when it changed, else None."""
        self.checked_t = t
        ok = all(self.fresh(n, t) for n in self.ecu_names)
        if ok == self.ok:
            return None
        self.ok = ok
        return ok

    def due(self, t: float) -> bool:
        """Whether the between-steps check falls due at t (and, if so, when the next one does)."""
        if t < self.next_check:
            return False
        self.next_check = t + CHECK_EVERY_S
        return True

    def reason(self, t: float) -> str:
        """Why communication is not ok at t, naming the messages."""
        names = sorted(self.ecu_names)
        silent = [n for n in names if t - self.last_good.get(n, -math.inf) > self.silence_timeout_s]
        stuck = [n for n in names if self.counters.stuck(n, self.stuck_limit)]
        parts = []
        if silent:
            parts.append("no good frame for > %.2f s: %s" % (self.silence_timeout_s, ", ".join(silent)))
        if stuck:
            parts.append("rolling counter stuck: " + ", ".join(stuck))
        return "; ".join(parts) or "ECU traffic incomplete"

    def restart(self) -> None:
        """The time base changed: nothing seen before counts."""
        self.last_good.clear()
        self.next_check = -math.inf
        self.checked_t = None
