"""JSON Schemas of the maintenance topics: /apu/cycle_summary and /apu/freeze_frame."""

from __future__ import annotations

from gateway.maintenance.freeze import ESTIMATE_FIELDS, FREEZE_FIELDS
from gateway.recording.schemas import DRAFT

_NUM_OR_NULL = {"type": ["number", "null"]}
_CODE = {"type": "object", "properties": {"fault": {"type": "string"}, "spn": {"type": "integer"},
                                          "fmi": {"type": "integer"}, "count": {"type": "integer"},
                                          "active": {"type": "boolean"}},
         "required": ["fault", "spn", "fmi", "count"]}


def cycle_summary() -> dict:
    fault = {"type": "object", "properties": {
        "fault": {"type": "string"}, "ata": {"type": "string"},
        "spn": {"type": "integer"}, "fmi": {"type": "integer"},
        "first_t": {"type": "number", "description": "first raise in the cycle, s"},
        "last_t": {"type": "number", "description": "last time active in the cycle, s"},
        "phase": {"type": ["string", "null"], "description": "APU mode at the first raise"},
        "phases": {"type": "array", "items": {"type": "string"}, "description": "every mode it was active in"},
        "peak_magnitude": {**_NUM_OR_NULL, "description": "largest |signature| component while active"},
        "peak_probability": {"type": "number", "minimum": 0, "maximum": 1},
        "occurrence_count": {"type": "integer"}, "raises": {"type": "integer"},
        "end": {"enum": ["active", "cleared", "cleared_by_dm11", "active_at_cycle_end"]}},
        "required": ["fault", "spn", "fmi", "first_t", "last_t", "phase", "peak_magnitude", "end"]}
    return {"$schema": DRAFT, "title": "apugw.CycleSummary",
            "description": "Every fault active during one APU operating cycle, and the codes previously active at its end.",
            "type": "object", "properties": {
                "t": {"type": "number"}, "unit": {"type": ["string", "null"]}, "cycle": {"type": "integer"},
                "start_t": _NUM_OR_NULL, "end_t": {"type": "number"},
                "ended_by": {"enum": ["ecu_silent", "end_of_run"]},
                "faults": {"type": "array", "items": fault},
                "previously_active": {"type": "array", "items": _CODE}},
            "required": ["t", "cycle", "end_t", "ended_by", "faults", "previously_active"]}


def freeze_frame() -> dict:
    named = lambda fields: {"type": "object", "properties": {f[0]: {**_NUM_OR_NULL, "description": f[3]}
                                                             for f in fields}}
    return {"$schema": DRAFT, "title": "apugw.FreezeFrame",
            "description": "The engine's state at a code's first raise (J1939-73 DM4; see gateway.maintenance.freeze).",
            "type": "object", "properties": {
                "t": {"type": "number"}, "cycle": {"type": "integer"}, "fault": {"type": "string"},
                "spn": {"type": "integer"}, "fmi": {"type": "integer"}, "occurrence_count": {"type": "integer"},
                "mode": {"type": ["string", "null"]},
                "values": named(FREEZE_FIELDS), "estimates": named(ESTIMATE_FIELDS),
                "posterior": {"type": "object", "additionalProperties": {"type": "number"}}},
            "required": ["t", "fault", "spn", "fmi", "occurrence_count", "mode", "values", "estimates", "posterior"]}
