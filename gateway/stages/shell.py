"""ShellState: what the imperative shell knows about itself that the pipeline reports."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass
class ShellState:
    """The shell's own health, owned and updated by the shell (gateway.runtime), handed to
    Pipeline.on_frame / tick / finish as an argument; the pipeline reads it only when a heartbeat or
    a /gateway/stats record falls due, and never writes it.

    log            the shell's log (an McapLog) or None: GW_Heartbeat.LogState and log_errors
    kernel_drops   frames the bus/kernel reports lost before the gateway saw them
    tx_errors      transmits that failed
    """

    log: Any = None
    kernel_drops: int = 0
    tx_errors: int = 0

    @property
    def log_state(self) -> str:
        """GW_Heartbeat.LogState: OFF (no log), ERROR (the log failed), OK."""
        if self.log is None:
            return "OFF"
        return "ERROR" if getattr(self.log, "failed", False) else "OK"

    @property
    def log_errors(self) -> int:
        """Records the log could not write."""
        return int(getattr(self.log, "log_errors", 0)) if self.log is not None else 0
