"""The fault catalogue: every hypothesis with its maintenance reference and fault code.

Codes follow SAE J1939-73: a proprietary SPN (range 520192-524287, here 520192 + the
hypothesis index of gateway.contract.HYPOTHESES) and an FMI:

    0  data valid but above normal range      (EGT hot, vibration high)
    1  data valid but below normal range      (oil pressure low)
    2  data erratic, intermittent or incorrect (fuel metering off its command; a sensor fault)
    7  mechanical system not responding        (hung start)
   11  root cause not known                    (unknown anomaly)

Severity gives the health state when the fault is latched (ADVISORY < CAUTION < WARNING;
a sensor fault gives SENSOR_FAULT); lamp is the DM1 lamp it lights.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from gateway.contract import HYPOTHESES

SPN_BASE = 520192
SPN_PROPRIETARY = (520192, 524287)
LAMPS = ("protect", "amber_warning", "red_stop", "malfunction")
SEVERITIES = ("NONE", "ADVISORY", "CAUTION", "WARNING", "SENSOR_FAULT")


@dataclass(frozen=True)
class FaultEntry:
    name: str
    index: int                 # index in HYPOTHESES (GW_HealthStatus.MapHypothesis)
    ata: str                   # ATA 100 / iSpec 2200 chapter 49 reference
    spn: int | None            # J1939 SPN (None: healthy has no code)
    fmi: int | None
    severity: str              # one of SEVERITIES
    lamp: str | None           # one of LAMPS
    description: str
    maintenance: str

    def as_dict(self) -> dict:
        return asdict(self)


_ENTRIES = (
    FaultEntry("healthy", 0, "", None, None, "NONE", None, "No fault", "None."),
    FaultEntry("egt_overtemp", 1, "ATA 49-80 / 49-70", SPN_BASE + 1, 0, "CAUTION", "amber_warning",
               "EGT runs hot for the speed and load (turbine or fuel-control degradation)",
               "Check EGT thermocouple harness and trend; borescope turbine section (49-80); "
               "check fuel control unit and nozzles (49-70)."),
    FaultEntry("hung_start", 2, "ATA 49-40", SPN_BASE + 2, 7, "CAUTION", "amber_warning",
               "Start acceleration slow or stalled below idle (weak starter or late light-off)",
               "Check starter and its supply, ignition exciter and igniter plugs, start fuel "
               "schedule (49-40)."),
    FaultEntry("oil_pressure_drop", 3, "ATA 49-90", SPN_BASE + 3, 1, "WARNING", "red_stop",
               "Oil pressure below its speed schedule (pump wear or leak)",
               "Check oil quantity and leaks, oil filter bypass indicator, lube pump and pressure "
               "regulating valve (49-90)."),
    FaultEntry("fuel_flow_anomaly", 4, "ATA 49-30", SPN_BASE + 4, 2, "CAUTION", "amber_warning",
               "Metered fuel flow departs from what the fuel command implies (metering fault)",
               "Check fuel control unit / metering valve, fuel filter and flow divider (49-30)."),
    FaultEntry("high_vibration", 5, "ATA 49-20", SPN_BASE + 5, 0, "CAUTION", "amber_warning",
               "Vibration above its speed-squared schedule (bearing wear or imbalance)",
               "Check vibration pickup mounting, engine mounts; inspect bearings, chip detector and "
               "rotor balance (49-20)."),
    FaultEntry("sensor_fault", 6, "ATA 49-70", SPN_BASE + 6, 2, "SENSOR_FAULT", "malfunction",
               "One sensor biased, drifting or stuck while the engine is fine",
               "Check the named sensor, its connector and harness; compare with a test set; "
               "replace the sensor if confirmed (49-70)."),
    FaultEntry("unknown", 7, "ATA 49-00", SPN_BASE + 7, 11, "ADVISORY", "amber_warning",
               "Anomaly outside the catalogued fault signatures",
               "Review the recorded MCAP log around the event; run APU test procedure (49-00)."),
)


class FaultCatalogue:
    """Lookup by hypothesis name, index or (SPN, FMI)."""

    def __init__(self, entries=_ENTRIES):
        self.entries: tuple[FaultEntry, ...] = tuple(entries)
        self._by_name = {e.name: e for e in self.entries}
        self._by_code = {(e.spn, e.fmi): e for e in self.entries if e.spn is not None}
        missing = set(HYPOTHESES) - set(self._by_name)
        if missing:
            raise ValueError(f"catalogue lacks hypotheses {sorted(missing)}")
        for e in self.entries:
            if e.spn is not None and not (SPN_PROPRIETARY[0] <= e.spn <= SPN_PROPRIETARY[1]):
                raise ValueError(f"{e.name}: SPN {e.spn} outside the proprietary range")

    @classmethod
    def default(cls) -> "FaultCatalogue":
        return cls()

    def __getitem__(self, name: str) -> FaultEntry:
        return self._by_name[name]

    def __iter__(self):
        return iter(self.entries)

    def by_code(self, spn: int, fmi: int) -> FaultEntry | None:
        return self._by_code.get((spn, fmi))

    def faults(self) -> tuple[FaultEntry, ...]:
        """Every entry with a fault code (all but healthy)."""
        return tuple(e for e in self.entries if e.spn is not None)
