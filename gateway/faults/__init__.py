"""Fault catalogue (ATA 49 references, J1939 SPN/FMI, severity, lamps) and DM1 fault-code frames."""

from gateway.faults.catalogue import FaultCatalogue, FaultEntry

__all__ = ["FaultCatalogue", "FaultEntry"]
