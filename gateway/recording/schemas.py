"""JSON Schemas (draft 2020-12) of the gateway's MCAP topics, one function per topic.

Foxglove reads these to plot the channels as they are; the tests validate every logged
message against its channel's schema. /apu/measurement is generated from the DBC (units in
"description", minimum/maximum from the signal's DBC range); the others follow the layout in
the team notes (docs: README "MCAP layout").
"""

from __future__ import annotations

from typing import Any, Iterable

from gateway.contract import AUXILIARY, HYPOTHESES, INPUTS, MEASURED, MEASURED_NAMES, MODES

DRAFT = "https://json-schema.org/draft/2020-12/schema"

_NUM_OR_NULL = {"type": ["number", "null"]}


def _obj(title: str, description: str, properties: dict[str, Any], required: Iterable[str] | None = None,
         additional: bool = True) -> dict[str, Any]:
    return {
        "$schema": DRAFT,
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": list(required if required is not None else properties),
        "additionalProperties": additional,
    }


def _t() -> dict[str, Any]:
    return {"type": "number", "description": "time, s (log time = t in ns)"}


def can_frame() -> dict[str, Any]:
    """/can/frames: one raw CAN or CAN FD frame (rx or tx), up to 64 data bytes, remote and error frames."""
    return _obj(
        "apugw.CanFrame",
        "One CAN / CAN FD frame as seen or sent by the gateway. data is lowercase hex, "
        "dlc is python-can's dlc (the data length in bytes; for a remote frame the requested length).",
        {
            "t": {"type": "number", "description": "frame timestamp, s"},
            "id": {"type": "integer", "minimum": 0, "maximum": 0x1FFFFFFF, "description": "arbitration id"},
            "ext": {"type": "boolean", "description": "29-bit (extended) identifier"},
            "fd": {"type": "boolean", "description": "CAN FD frame"},
            "brs": {"type": "boolean", "description": "FD bit rate switch"},
            "esi": {"type": "boolean", "description": "FD error state indicator"},
            "rtr": {"type": "boolean", "description": "remote transmission request"},
            "err": {"type": "boolean", "description": "error frame"},
            "dlc": {"type": "integer", "minimum": 0, "maximum": 64, "description": "data length, bytes"},
            "data": {"type": "string", "pattern": "^([0-9a-f]{2}){0,64}$", "description": "payload, lowercase hex"},
            "channel": {"type": ["string", "null"], "description": "bus channel the frame was on"},
            "dir": {"enum": ["rx", "tx"], "description": "received by or transmitted by the gateway"},
            "ts_src": {"enum": ["bus", "recorded", "host"],
                       "description": "bus: interface timestamp; recorded: from a replayed file; host: host clock"},
        },
        additional=False,
    )


def measurement(db=None) -> dict[str, Any]:
    """/apu/measurement: the measurement vector y, the inputs u and the auxiliary channels (null = not valid).

    Generated from the DBC `db` (a cantools Database; the shipped DBC when None): the unit and the
    DBC signal in "description", "minimum"/"maximum" from the signal's range.
    """
    if db is None:
        from gateway.contract import load_database
        db = load_database()
    props: dict[str, Any] = {"t": _t()}
    for name, msg_name, sig_name, unit in MEASURED + INPUTS + AUXILIARY:
        sig = db.get_message_by_name(msg_name).get_signal_by_name(sig_name)
        unit = sig.unit or unit
        desc = f"{unit or 'dimensionless'}; DBC {msg_name}.{sig_name}"
        if sig.choices:
            desc += "; values: " + ", ".join(f"{int(k)}={v}" for k, v in sorted(sig.choices.items()))
        if sig.comment:
            desc += f"; {sig.comment}"
        p: dict[str, Any] = {"type": ["number", "null"], "description": desc}
        if unit:
            p["unit"] = unit  # not a JSON Schema keyword: annotations for tools and people
        if sig.minimum is not None:
            p["minimum"] = sig.minimum
        if sig.maximum is not None:
            p["maximum"] = sig.maximum
        props[name] = p
    props["mode_name"] = {"enum": [*MODES, None], "description": "Mode's DBC value name (null when not valid)"}
    required = ["t", *(m[0] for m in MEASURED + INPUTS)]  # auxiliary channels may be absent
    return _obj("apugw.Measurement", "Decoded and assembled ECU measurement vector (null = not valid or stale).",
                props, required)


def _named(names: Iterable[str], item: dict[str, Any], description: str) -> dict[str, Any]:
    names = list(names)
    return {"type": "object", "description": description,
            "properties": {n: dict(item) for n in names}, "required": names, "additionalProperties": False}


def estimate(state_names: Iterable[str]) -> dict[str, Any]:
    """/apu/estimate: the EKF's posterior state x and sqrt(diag(P))."""
    state_names = list(state_names)
    return _obj("apugw.Estimate", "EKF state estimate and its standard deviation (sqrt of P's diagonal).", {
        "t": _t(),
        "state": _named(state_names, _NUM_OR_NULL, "x, by state name"),
        "std": _named(state_names, {"type": ["number", "null"], "minimum": 0}, "sqrt(P_ii), by state name"),
    })


def innovation(measured_names: Iterable[str] = MEASURED_NAMES) -> dict[str, Any]:
    """/apu/innovation: r = y - y_hat, r_i / sqrt(S_ii), NIS = r^T S^-1 r with its degrees of freedom."""
    measured_names = list(measured_names)
    return _obj("apugw.Innovation", "EKF innovation (null where the measurement was skipped), NIS and gating.", {
        "t": _t(),
        "innovation": _named(measured_names, _NUM_OR_NULL, "r = y - h(x_pred)"),
        "normalized": _named(measured_names, _NUM_OR_NULL, "r_i / sqrt(S_ii)"),
        "nis": {"type": ["number", "null"], "minimum": 0, "description": "r^T S^-1 r"},
        "dof": {"type": "integer", "minimum": 0, "description": "number of measurements in the update"},
        "gated": {"type": "array", "items": {"enum": measured_names}, "uniqueItems": True,
                  "description": "measurements rejected as outliers"},
    })


def posterior(hypotheses: Iterable[str] = HYPOTHESES) -> dict[str, Any]:
    """/apu/posterior: P(F_i | r_1:k) for each hypothesis, and the MAP hypothesis."""
    hypotheses = list(hypotheses)
    prob = {"type": "number", "minimum": 0, "maximum": 1}
    return _obj("apugw.Posterior", "Fault hypothesis posterior probabilities.", {
        "t": _t(),
        "posterior": _named(hypotheses, prob, "P(F_i | r_1:k)"),
        "map": {"enum": hypotheses, "description": "maximum a posteriori hypothesis"},
        "map_probability": prob,
    })


def health(health_states: Iterable[str] | None = None, faults: Iterable[str] | None = None) -> dict[str, Any]:
    """/apu/health: health state, decision, latched alarms and fault-code events."""
    from gateway.contract import FAULTS, HEALTH_STATES
    states = list(health_states or HEALTH_STATES)
    event = {
        "type": "object",
        "properties": {
            "kind": {"enum": ["raised", "cleared"]},
            "fault": {"type": "string"},
            "spn": {"type": "integer", "minimum": 0, "maximum": 524287},
            "fmi": {"type": "integer", "minimum": 0, "maximum": 31},
            "occurrence_count": {"type": "integer", "minimum": 0, "maximum": 127},
        },
        "required": ["kind", "fault", "spn", "fmi", "occurrence_count"],
    }
    alarms_items: dict[str, Any] = {"type": "string"}
    if faults is not None:
        alarms_items = {"enum": list(faults)}
    return _obj("apugw.Health", "Gateway health state, decision and fault code events "
                f"(catalogued faults: {', '.join(FAULTS)}).", {
        "t": _t(),
        "health_state": {"enum": states},
        "decision": {"type": "string"},
        "alarms": {"type": "array", "items": alarms_items, "description": "latched fault names"},
        "event": {"anyOf": [{"type": "null"}, event]},
    })


def stats() -> dict[str, Any]:
    """/gateway/stats (1 Hz): frame counters, rates, error counts by kind, drops, log errors."""
    count = {"type": "integer", "minimum": 0}
    return _obj("apugw.Stats", "Gateway counters, once a second.", {
        "t": _t(),
        "frames_rx": count,
        "frames_tx": count,
        "rates_fps": {"type": "object", "additionalProperties": {"type": ["number", "null"], "minimum": 0},
                      "description": "frames/s by message name"},
        "errors": {"type": "object", "additionalProperties": count, "description": "count by error kind"},
        "unknown_ids": count,
        "clashes": count,
        "dropped": count,
        "log_errors": count,
        "foxglove": {"type": "object", "additionalProperties": count,
                     "description": "only with --foxglove: messages served to subscribed clients, SDK errors, "
                                    "clients and subscriptions now, the SDK's outbox-full notices (a slow "
                                    "client losing messages; the SDK does not count the messages it drops)"},
    }, required=["t", "frames_rx", "frames_tx", "rates_fps", "errors", "unknown_ids", "clashes", "dropped",
                 "log_errors"])


def sim_truth(measured_names: Iterable[str] = MEASURED_NAMES) -> dict[str, Any]:
    """/sim/truth: the simulator's true plant outputs and the injected fault level."""
    props: dict[str, Any] = {"t": _t()}
    units = {m[0]: m[3] for m in MEASURED}
    for n in measured_names:
        props[n] = {"type": ["number", "null"], "description": f"true value, {units.get(n, '')}".rstrip(", ")}
    props["fault_level"] = {"type": "number", "minimum": 0, "maximum": 1,
                            "description": "injected fault level, 0 (none) .. 1 (full magnitude)"}
    return _obj("apugw.SimTruth", "Simulator ground truth.", props)


def sim_labels() -> dict[str, Any]:
    """/sim/labels (once): the scenario's labels; further keys allowed."""
    num = {"type": ["number", "null"]}
    return _obj("apugw.SimLabels", "Scenario labels written once by the simulator.", {
        "t": _t(),
        "fault": {"enum": list(HYPOTHESES[:7])},
        "onset_s": num,
        "ramp_s": num,
        "magnitude": num,
        "sensor": {"type": ["string", "null"]},
        "kind": {"type": ["string", "null"]},
        "seed": {"type": ["integer", "null"]},
        "mismatch": num,
        "noise_scale": num,
        "duration_s": num,
    }, required=["t", "fault"])


def standard(state_names: Iterable[str], db=None, sim: bool = False) -> dict[str, dict[str, Any]]:
    """topic -> schema for the gateway's standard topics (and the simulator's when `sim`)."""
    out = {
        "/apu/measurement": measurement(db),
        "/apu/estimate": estimate(state_names),
        "/apu/innovation": innovation(),
        "/apu/posterior": posterior(),
        "/apu/health": health(),
        "/gateway/stats": stats(),
    }
    if sim:
        out["/sim/truth"] = sim_truth()
        out["/sim/labels"] = sim_labels()
    return out


__all__ = ["can_frame", "measurement", "estimate", "innovation", "posterior", "health", "stats",
           "sim_truth", "sim_labels", "standard", "DRAFT"]
