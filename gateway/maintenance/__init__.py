"""Maintenance fault memory: J1939-73 DM1/DM2/DM3/DM4/DM11 by J1939-21 requests, and the fault history.

- memory.FaultMemory: active / previously active codes, counts, the cycle's faults (functional core)
- freeze: freeze frames and their DM4 payload
- j1939: ids, Request, Acknowledgment, RTS/CTS transport (frames in, frames out)
- node.MaintenanceNode: what the pipeline holds; answers requests, obeys or refuses clears
- history.FaultHistory: the per-unit SQLite history (WAL, one writer)
"""

from gateway.maintenance.memory import Code, CycleFault, FaultMemory
from gateway.maintenance.node import MaintenanceNode

__all__ = ["Code", "CycleFault", "FaultMemory", "MaintenanceNode"]
