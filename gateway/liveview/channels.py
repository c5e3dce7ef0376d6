"""What the live view serves besides the MCAP's own records: schemas and records, no I/O.

The MCAP's channels are served with the schemas the pipeline registers (gateway.recording.schemas,
one source for both). The extra channels are the forms that plot well live:

    /ecu/<Message>       every DBC signal of one ECU message as a scalar field, at the frame's time
                         (null where the payload could not be decoded: DLC, CRC)
    /apu/fault_events    one record per fault code raised or cleared: the event of /apu/health, flat
    /gateway/events      the gateway's events as foxglove.Log (Foxglove's Log panel), level by kind

A record's time is the frame time it carries (`t`, s), so a live view and the file agree.
"""

from __future__ import annotations

import math
from typing import Any

from gateway.recording import schemas

FAULT_EVENTS_TOPIC = "/apu/fault_events"
EVENTS_TOPIC = "/gateway/events"
ECU_PREFIX = "/ecu/"

# foxglove.Log levels (foxglove.messages.LogLevel): gateway event kinds that mean trouble are warnings
LOG_INFO, LOG_WARNING, LOG_ERROR = 2, 3, 4
_WARNING_KINDS = {"comm_fault", "id_clash", "bus_error", "bus_reopen_failed", "time_base", "log_error"}


def ecu_message_schema(message) -> dict[str, Any]:
    """JSON Schema of /ecu/<message>: t and every signal of the cantools `message` as a number.

    Unit, DBC range and value table go into each field's description, as /apu/measurement's do."""
    props: dict[str, Any] = {"t": {"type": "number", "description": "frame time, s"}}
    for sig in message.signals:
        desc = f"{sig.unit or 'dimensionless'}; DBC {message.name}.{sig.name}"
        if sig.choices:
            desc += "; values: " + ", ".join(f"{int(k)}={v}" for k, v in sorted(sig.choices.items()))
        prop: dict[str, Any] = {"type": ["number", "null"], "description": desc}
        if sig.unit:
            prop["unit"] = sig.unit
        props[sig.name] = prop
    return {"$schema": schemas.DRAFT, "title": f"apugw.ecu.{message.name}",
            "description": f"Decoded DBC signals of {message.name} (0x{message.frame_id:X}), one record per frame.",
            "type": "object", "properties": props, "required": ["t"], "additionalProperties": False}


def ecu_record(t: float, signal_names, values: dict | None) -> dict[str, Any]:
    """/ecu/<message> record: {t, signal: value} (None for every signal when `values` is None)."""
    rec: dict[str, Any] = {"t": t}
    get = (values or {}).get
    for name in signal_names:
        v = get(name)
        rec[name] = None if v is None or v != v or v in (math.inf, -math.inf) else float(v)
    return rec


def fault_event_schema() -> dict[str, Any]:
    """JSON Schema of /apu/fault_events: t plus the event object of /apu/health's schema."""
    event = next(s for s in schemas.health()["properties"]["event"]["anyOf"] if s.get("type") == "object")
    props = {"t": {"type": "number", "description": "frame time of the step that raised or cleared it, s"},
             **event["properties"],
             "health_state": schemas.health()["properties"]["health_state"]}
    return {"$schema": schemas.DRAFT, "title": "apugw.FaultEvent",
            "description": "A fault code raised or cleared (the event of an /apu/health record).",
            "type": "object", "properties": props, "required": ["t", *event["required"]]}


def fault_event_record(health: dict) -> dict[str, Any] | None:
    """The /apu/fault_events record of an /apu/health record, None when it carries no event."""
    ev = health.get("event")
    if not ev:
        return None
    return {"t": health["t"], **ev, "health_state": health.get("health_state")}


def log_fields(event: dict) -> tuple[float, int, str]:
    """(t, foxglove.Log level, message) of a /gateway/events record {t, kind, text}."""
    kind = str(event.get("kind", ""))
    level = LOG_WARNING if kind in _WARNING_KINDS else LOG_INFO
    return float(event["t"]), level, f"{kind}: {event.get('text', '')}"


def frame_record(msg, direction: str, ts_source: str) -> dict[str, Any]:
    """The /can/frames record of a python-can Message (schemas.can_frame(); as the MCAP log writes it)."""
    data = bytes(msg.data or b"")
    return {"t": msg.timestamp, "id": msg.arbitration_id, "ext": bool(msg.is_extended_id), "fd": bool(msg.is_fd),
            "brs": bool(msg.bitrate_switch), "esi": bool(msg.error_state_indicator),
            "rtr": bool(msg.is_remote_frame), "err": bool(msg.is_error_frame), "dlc": int(msg.dlc),
            "data": data.hex(), "channel": None if msg.channel is None else str(msg.channel),
            "dir": direction, "ts_src": ts_source}
