"""The golden runs and their fingerprints: what the pipeline decided, as plain JSON.

A fingerprint of a run through `gateway.pipeline.Pipeline` (default configuration, DBC and type) holds

    input      what was run (the scenario, or the log file with its SHA-256)
    frames     frames by kind: received by message name (or `unknown`, `remote`, `error`), sent by
               message name, the pipeline's final /gateway/stats counters (errors by kind), the
               lines of the file that could not be read
    health     every /apu/health record: [t, health_state, decision, alarms]
    codes      every fault-code event: [t, raised|cleared, fault, SPN, FMI, occurrence count]
    events     every /gateway/events record: [t, kind]
    map        the posterior's most probable hypothesis at each change: [t, hypothesis]
    samples    posterior, EKF state and standard deviation at the first step at or after
               5, 15, 25, ... s

Times are seconds from the run's first frame (a recorded log's epoch stamps would drown any
relative tolerance). Floats are written to 10 significant digits; `compare` holds them to
TOLERANCE, far wider than the writing and far narrower than anything a change of the method moves.
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from dataclasses import asdict
from pathlib import Path

import can

from gateway.config import load_config
from gateway.contract import load_database
from gateway.pipeline import Pipeline
from gateway.runtime.replay import replay_file
from sim.scenario import Scenario, ScenarioRun

HERE = Path(__file__).resolve().parent
RECORDED_LOG = HERE.parent / "data" / "golden_recorded.log"

# |got - want| <= abs + rel * |want|, for every float of a fingerprint
TOLERANCE = {"rel": 1e-6, "abs": 1e-9}
SAMPLE_EVERY_S = 10.0
SIGNIFICANT = 10

# two simulated cycles (the bench ECU) and one recorded log (tests/data, made by make_log.py)
CASES = {
    "healthy_cycle": Scenario(duration_s=60.0, seed=3),
    "oil_pressure_drop_cycle": Scenario(duration_s=75.0, seed=3, fault="oil_pressure_drop", onset_s=30.0,
                                        ramp_s=5.0, magnitude=60.0),
    "recorded_log": RECORDED_LOG,
}

_TOPICS = ("/apu/health", "/gateway/events", "/apu/posterior", "/apu/estimate", "/gateway/stats")


def _round(v):
    """Floats to SIGNIFICANT digits, recursively; everything else as it is."""
    if isinstance(v, float):
        return float(f"{v:.{SIGNIFICANT}g}")
    if isinstance(v, dict):
        return {k: _round(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_round(x) for x in v]
    return v


class FingerprintSink:
    """A pipeline sink that counts frames by kind and keeps the records a fingerprint is made of."""

    def __init__(self, db) -> None:
        self.names = {(m.frame_id, m.is_extended_frame): m.name for m in db.messages}
        self.rx: Counter = Counter()
        self.tx: Counter = Counter()
        self.records: dict[str, list[dict]] = {topic: [] for topic in _TOPICS}
        self.t0: float | None = None

    def _kind(self, msg: can.Message) -> str:
        if msg.is_error_frame:
            return "error"
        if msg.is_remote_frame:
            return "remote"
        return self.names.get((msg.arbitration_id, msg.is_extended_id), "unknown")

    def frame(self, msg: can.Message, direction: str = "rx", ts_source: str = "bus") -> None:
        if direction == "rx":
            if self.t0 is None:
                self.t0 = msg.timestamp
            self.rx[self._kind(msg)] += 1
        else:
            self.tx[self._kind(msg)] += 1

    def add_channel(self, topic: str, schema: dict) -> None:
        pass

    def wants(self, topic: str) -> bool:
        return topic in self.records

    def json(self, topic: str, t: float, obj: dict) -> None:
        if topic in self.records:
            self.records[topic].append(obj)


def run_case(name: str) -> dict:
    """Run one golden case through a fresh Pipeline and return its fingerprint."""
    case = CASES[name]
    db = load_database()
    sink = FingerprintSink(db)
    pipe = Pipeline(db, load_config(), sink, ts_source="recorded")
    problems: list = []
    if isinstance(case, Path):
        result = replay_file(case, pipe, progress=False)
        problems = [[p.line, p.reason] for p in result.problems]
        source = {"log": case.relative_to(HERE.parent.parent).as_posix(),
                  "sha256": hashlib.sha256(case.read_bytes()).hexdigest()}
    else:
        for kind, item in ScenarioRun(case):
            if kind == "frame":
                pipe.on_frame(item)
        pipe.finish()
        source = {"scenario": {k: v for k, v in asdict(case).items() if v is not None}}
    return {"case": name, "input": source, "tolerance": TOLERANCE, **_digest(sink, problems)}


def _digest(sink: FingerprintSink, problems: list) -> dict:
    t0 = sink.t0 if sink.t0 is not None else 0.0
    rel = lambda t: t - t0                                          # noqa: E731
    rec = sink.records
    stats = dict(rec["/gateway/stats"][-1]) if rec["/gateway/stats"] else {}
    for volatile in ("t", "rates_fps"):
        stats.pop(volatile, None)
    health = [[rel(h["t"]), h["health_state"], h["decision"], list(h["alarms"])] for h in rec["/apu/health"]]
    codes = [[rel(h["t"]), e["kind"], e["fault"], e["spn"], e["fmi"], e["occurrence_count"]]
             for h in rec["/apu/health"] if (e := h.get("event"))]
    events = [[rel(e["t"]), e["kind"]] for e in rec["/gateway/events"]]
    return _round({
        "frames": {"rx": dict(sorted(sink.rx.items())), "tx": dict(sorted(sink.tx.items())),
                   "stats": stats, "file_problems": problems},
        "health": health, "codes": codes, "events": events,
        "map": _map_changes(rec["/apu/posterior"], rel),
        "samples": _samples(rec["/apu/posterior"], rec["/apu/estimate"], rel),
    })


def _map_changes(posteriors: list[dict], rel) -> list:
    out, last = [], None
    for p in posteriors:
        if p["map"] != last:
            last = p["map"]
            out.append([rel(p["t"]), last])
    return out


def _samples(posteriors: list[dict], estimates: list[dict], rel) -> list[dict]:
    """Posterior and estimate at the first step at or after each sample time (both are logged at
    every step with the default estimator_every_n = 1; an estimate is matched by its time)."""
    by_t = {e["t"]: e for e in estimates}
    out, due = [], SAMPLE_EVERY_S / 2
    for p in posteriors:
        if rel(p["t"]) >= due:
            e = by_t.get(p["t"], {})
            out.append({"t": rel(p["t"]), "posterior": p["posterior"],
                        "state": e.get("state"), "std": e.get("std")})
            while due <= rel(p["t"]):
                due += SAMPLE_EVERY_S
    return out


def path_of(name: str) -> Path:
    return HERE / f"{name}.json"


def dumps(fp, indent: str = "") -> str:
    """JSON text with one line per row (a health change, a code, a sample's posterior), for a
    fingerprint that reads, and diffs in git, one decision per line."""
    inner = indent + "  "
    if isinstance(fp, dict) and any(isinstance(v, (dict, list)) for v in fp.values()):
        items = [f"{inner}{json.dumps(k)}: {dumps(v, inner)}" for k, v in fp.items()]
        return "{\n" + ",\n".join(items) + "\n" + indent + "}"
    if isinstance(fp, list) and any(isinstance(v, (dict, list)) for v in fp):
        rows = [json.dumps(v) if isinstance(v, list) and "{" not in json.dumps(v) else dumps(v, inner) for v in fp]
        return "[\n" + ",\n".join(inner + r for r in rows) + "\n" + indent + "]"
    return json.dumps(fp)
