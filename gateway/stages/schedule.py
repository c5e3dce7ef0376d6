"""TransmitSchedule: the gateway's periodic frames and records, due by frame time."""

from __future__ import annotations

import math


class TransmitSchedule:
    """One deadline per periodic output (health, probabilities, estimates, heartbeat, DM1, stats).

    An output is due at t when it has no deadline yet or t reached it; its next deadline is then
    one period later, or one period after t when t is more than a period late (no burst of
    catch-up frames after a gap). A frame sent out of turn (a health change, new DM1 codes)
    restarts its period (`sent`). `earliest` is a lower bound of all deadlines (-inf while any is
    unset): nothing can fall due before it."""

    def __init__(self, periods: dict[str, float]) -> None:
        self.periods = dict(periods)
        self.next_due: dict[str, float | None] = {k: None for k in self.periods}
        self.earliest = -math.inf

    def due(self, key: str, t: float) -> bool:
        nd = self.next_due[key]
        if nd is None or t >= nd:
            period = self.periods[key]
            self.next_due[key] = (t + period) if nd is None or t - nd > period else nd + period
            return True
        return False

    def sent(self, key: str, t: float) -> None:
        self.next_due[key] = t + self.periods[key]

    def settle(self) -> None:
        """After a round of `due` checks: the new lower bound of the deadlines."""
        due = self.next_due.values()
        self.earliest = -math.inf if None in due else min(due)

    def restart(self) -> None:
        self.next_due = {k: None for k in self.periods}
        self.earliest = -math.inf
