"""Stats: the pipeline's counters, and the /gateway/stats record made of them."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field


@dataclass
class Stats:
    frames_rx: int = 0
    frames_tx: int = 0
    unknown_ids: int = 0
    clashes: int = 0
    vectors: int = 0
    decoded: int = 0          # frames whose values reached the assembler
    errors: Counter = field(default_factory=Counter)
    per_message: Counter = field(default_factory=Counter)

    def error_total(self) -> int:
        return sum(self.errors.values())

    def record(self, t: float, rates: dict | None, shell) -> dict:
        """The /gateway/stats record at t (schema gateway.recording.schemas.stats), the shell's
        counters (a gateway.stages.ShellState) with the pipeline's."""
        return {"t": t, "frames_rx": self.frames_rx, "frames_tx": self.frames_tx, "rates_fps": rates or {},
                "errors": dict(self.errors), "unknown_ids": self.unknown_ids, "clashes": self.clashes,
                "dropped": shell.kernel_drops, "log_errors": shell.log_errors, "vectors": self.vectors,
                "decoded": self.decoded, "tx_errors": shell.tx_errors}


class MessageRates:
    """Frames per second of each message between one stats record and the next:
    rate = (count now - count then) / (t now - t then); none for the first record."""

    def __init__(self) -> None:
        self.prev_t: float | None = None
        self.prev_counts: Counter = Counter()

    def since_last(self, t: float, counts: Counter) -> dict[str, float]:
        rates = {}
        if self.prev_t is not None and t > self.prev_t:
            dt = t - self.prev_t
            rates = {name: (n - self.prev_counts.get(name, 0)) / dt for name, n in counts.items()}
        self.prev_t = t
        self.prev_counts = Counter(counts)
        return rates

    def restart(self) -> None:
        self.prev_t = None
