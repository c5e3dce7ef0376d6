"""The wire contract in code: where the DBC is, and the names everybody shares.

The DBC (`dbc/apu.dbc`) is the single source of truth for ids, scaling, units,
ranges and cycle times. This module only names things the rest of the code
addresses by name: the measured channels in the order of the measurement vector,
the ECU inputs, the fault hypotheses and the health states. Their spelling is the
DBC's (value tables) and design.md's (fault names).
"""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path

import cantools

from gateway.errors import UsageError

# Measurement vector y, in this order everywhere (EKF, MCAP, JSON): name, DBC message, DBC signal, unit.
MEASURED: tuple[tuple[str, str, str, str], ...] = (
    ("rotor_speed", "APU_EngineData1", "RotorSpeed", "rpm"),
    ("egt", "APU_EngineData1", "EGT", "K"),
    ("oil_pressure", "APU_EngineData2", "OilPressure", "kPa"),
    ("fuel_flow", "APU_EngineData1", "FuelFlow", "kg/h"),
    ("vibration", "APU_EngineData2", "Vibration", "mm/s"),
)
MEASURED_NAMES: tuple[str, ...] = tuple(m[0] for m in MEASURED)

# Input vector u (the ECU's commands and the ambient), in this order.
INPUTS: tuple[tuple[str, str, str, str], ...] = (
    ("mode", "APU_Control", "Mode", ""),
    ("speed_setpoint", "APU_Control", "SpeedSetpoint", "rpm"),
    ("fuel_command", "APU_Control", "FuelCommand", "%"),
    ("generator_load", "APU_Control", "GeneratorLoad", "kW"),
    ("bleed_demand", "APU_Control", "BleedDemand", "%"),
    ("starter_on", "APU_Control", "StarterOn", ""),
    ("inlet_temp", "APU_Ambient", "InletTemp", "K"),
    ("ambient_pressure", "APU_Ambient", "AmbientPressure", "kPa"),
)
INPUT_NAMES: tuple[str, ...] = tuple(i[0] for i in INPUTS)

# Extra channel that is decoded and logged but not part of y.
AUXILIARY: tuple[tuple[str, str, str, str], ...] = (
    ("oil_temp", "APU_EngineData2", "OilTemp", "degC"),
)
AUX_NAMES: tuple[str, ...] = tuple(a[0] for a in AUXILIARY)

# Operating modes, as APU_Control.Mode's value table.
MODES: tuple[str, ...] = ("OFF", "START", "ACCEL", "RUN", "LOAD", "COOLDOWN", "SHUTDOWN")

# Fault hypotheses F0..Fn (design.md), index = GW_HealthStatus.MapHypothesis raw value.
HYPOTHESES: tuple[str, ...] = (
    "healthy",
    "egt_overtemp",
    "hung_start",
    "oil_pressure_drop",
    "fuel_flow_anomaly",
    "high_vibration",
    "sensor_fault",
    "unknown",
)
FAULTS: tuple[str, ...] = HYPOTHESES[1:7]  # the six catalogued faults, without healthy and unknown

# Health states, index = GW_HealthStatus.HealthState raw value.
HEALTH_STATES: tuple[str, ...] = ("NORMAL", "ADVISORY", "CAUTION", "WARNING", "SENSOR_FAULT", "COMM_FAULT")

ECU_MESSAGES: tuple[str, ...] = ("APU_EngineData1", "APU_EngineData2", "APU_Control", "APU_Ambient")
GATEWAY_MESSAGES: tuple[str, ...] = (
    "GW_HealthStatus", "GW_FaultProbabilities", "GW_Estimates", "GW_Heartbeat", "DM1", "DM2", "ACKM", "TP_CM_BAM",
    "TP_DT",
)

# Raw value that means "not available" (J1939 convention), by signal length in bits.
NOT_AVAILABLE_RAW = {8: 0xFF, 16: 0xFFFF}


def default_dbc_path() -> Path:
    """The DBC shipped with the package: `dbc/apu.dbc` in a checkout, `gateway/_dbc/apu.dbc` in a wheel.

    `APUGW_DBC` in the environment overrides it.
    """
    env = os.environ.get("APUGW_DBC")
    if env:
        return Path(env)
    return Path(__file__).resolve().parent / "_dbc" / "apu.dbc"


def required_signals() -> dict[str, set[str]]:
    """Message name -> signals the gateway cannot work without."""
    need: dict[str, set[str]] = {}
    for _, msg, sig, _ in MEASURED + INPUTS + AUXILIARY:
        need.setdefault(msg, set()).add(sig)
    for msg in ECU_MESSAGES:
        need[msg] |= {"CRC", "Counter"}
    need["GW_HealthStatus"] = {"CRC", "Counter", "HealthState", "MapHypothesis", "MapProbability"}
    need["GW_FaultProbabilities"] = {"CRC", "Counter", "ProbPage"} | {f"P_{h}" for h in HYPOTHESES}
    need["GW_Estimates"] = {"CRC", "Counter", "EstPage", "RotorSpeedEst", "EGTEst", "OilPressureEst",
                            "FuelFlowEst", "VibrationEst"}
    need["GW_Heartbeat"] = {"CRC", "Counter", "GatewayState"}
    need["DM1"] = {"DTC1_SPN_Low", "DTC1_SPN_High", "DTC1_FMI", "DTC1_OC"}
    return need


def check_database(db: cantools.database.can.Database, where: str) -> None:
    """Raise UsageError naming each message or signal the gateway needs and `db` lacks."""
    problems = []
    names = {m.name: m for m in db.messages}
    for msg, signals in required_signals().items():
        if msg not in names:
            problems.append(f"message {msg} is missing")
            continue
        have = {s.name for s in names[msg].signals}
        for sig in sorted(signals - have):
            problems.append(f"signal {msg}.{sig} is missing")
    if problems:
        raise UsageError(f"{where}: not a usable APU DBC: " + "; ".join(problems)
                         + " (compare with the shipped dbc/apu.dbc)")


@lru_cache(maxsize=8)
def _load(path: str, mtime: float) -> cantools.database.can.Database:
    return cantools.database.load_file(path, database_format="dbc", strict=True)


def load_database(path: str | os.PathLike | None = None) -> cantools.database.can.Database:
    """Load and check the DBC (strict mode). Errors become UsageError with the file named."""
    p = Path(path) if path is not None else default_dbc_path()
    if not p.is_file():
        raise UsageError(f"{p}: DBC file not found (give --dbc PATH, or set APUGW_DBC)")
    try:
        db = _load(str(p), p.stat().st_mtime)
    except Exception as exc:  # cantools raises several types; all mean the same to a user
        raise UsageError(f"{p}: cannot load DBC: {exc}") from exc
    check_database(db, str(p))
    return db


def cycle_time_s(message: cantools.database.can.Message) -> float | None:
    """GenMsgCycleTime in seconds, or None for event messages."""
    return message.cycle_time / 1000.0 if message.cycle_time else None


def e2e_data_id(message: cantools.database.can.Message) -> int | None:
    """The message's AUTOSAR E2E profile 2 data id (DBC attribute E2EDataId), None if unprotected."""
    attr = message.dbc.attributes.get("E2EDataId") if message.dbc else None
    if attr is None or not attr.value:
        return None
    return int(attr.value)
