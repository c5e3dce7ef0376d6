"""Shared plumbing of the reliability tests (no tests here; imported by tests/test_reliability_*.py,
tests/vcan/test_vcan_reliability.py and bench/bench_reliability.py).

Healthy ECU traffic: the simulator's healthy scenarios (sim.scenario) when they are there, else a
steady RUN at 100 % speed built here with cantools on dbc/apu.dbc and E2E profile 2 (the values
are the gateway model's steady state plus the design's sensor noise, so a healthy pipeline has no
reason to raise anything). Frames are in time order; every ECU message at its DBC cycle time.
"""

from __future__ import annotations

import math
import tempfile
from collections import Counter
from pathlib import Path
from typing import Iterable

import can
import numpy as np

from gateway.codec.e2e import protect
from gateway.config import load_config
from gateway.contract import ECU_MESSAGES, e2e_data_id, load_database
from gateway.pipeline import CollectingSink, Pipeline

DB = load_database()
# The hand-made steady traffic below (STEADY) is a made-up unit, not a healthy unit of the shipped type
# (its vibration alone is ~3 scales above the type's): the type's reference would rightly call it degraded.
# These tests are about what bad frames do, so they diagnose it within the run only; the simulated cycles
# (sim_available) are healthy units of the type and are diagnosed with the whole configuration (CFG_TYPE).
CFG_TYPE = load_config()
CFG = load_config(None, {"reference": {"calibrated": False}})
MSG = {n: DB.get_message_by_name(n) for n in ECU_MESSAGES}
ECU_IDS = {n: MSG[n].frame_id for n in ECU_MESSAGES}
PERIOD = {"APU_EngineData1": 0.010, "APU_EngineData2": 0.020, "APU_Control": 0.050, "APU_Ambient": 0.100}
OFFSET = {"APU_EngineData1": 0.0, "APU_EngineData2": 0.002, "APU_Control": 0.004, "APU_Ambient": 0.006}
GW_IDS = {(m.frame_id, m.is_extended_frame) for m in DB.messages if m.name not in ECU_MESSAGES}

# The gateway model's steady state at 100 % with FuelCommand 60 % (see gateway/estimation/model.py):
# W = 1.6 * 60 = 96 kg/h, T = 288.15 + 20 + 3.5 * 96 = 644.15 K, P = 5 + 20 + 330 = 355 kPa, V = 3.3 mm/s.
STEADY = {"RotorSpeed": 50500.0, "EGT": 644.15, "FuelFlow": 96.0, "OilPressure": 355.0, "OilTemp": 80.0,
          "Vibration": 3.3}
NOISE = {"RotorSpeed": 820.0, "EGT": 12.4, "FuelFlow": 1.5, "OilPressure": 18.7, "OilTemp": 0.5, "Vibration": 0.25}
CONTROL = {"Mode": 3, "StarterOn": 0, "SpeedSetpoint": 50500, "FuelCommand": 60.0, "GeneratorLoad": 0,
           "BleedDemand": 0.0}
AMBIENT = {"InletTemp": 288.15, "AmbientPressure": 101.32}


def encode(name: str, values: dict, counter: int) -> bytes:
    """A DBC-encoded, E2E-protected payload of ECU message `name`."""
    m = MSG[name]
    full = {s.name: 0 for s in m.signals}
    full.update(values)
    p = bytearray(m.encode(full, strict=False))
    protect(p, e2e_data_id(m), counter)
    return bytes(p)


def message(name: str, payload: bytes, t: float, **kw) -> can.Message:
    return can.Message(timestamp=t, arbitration_id=MSG[name].frame_id, is_extended_id=False, data=payload,
                       is_rx=True, **kw)


def steady_frames(duration_s: float, seed: int = 0, t0: float = 1000.0) -> list[can.Message]:
    """Healthy steady RUN traffic for `duration_s`: all four ECU messages at their cycle times."""
    rng = np.random.default_rng(seed)
    events = []
    for name in ECU_MESSAGES:
        n = int(round(duration_s / PERIOD[name]))
        for k in range(n):
            events.append((t0 + OFFSET[name] + k * PERIOD[name], name, k))
    events.sort()
    out = []
    for t, name, k in events:
        if name == "APU_Control":
            vals = CONTROL
        elif name == "APU_Ambient":
            vals = AMBIENT
        else:
            vals = {s: STEADY[s] + NOISE[s] * rng.standard_normal()
                    for s in ("RotorSpeed", "EGT", "FuelFlow", "OilPressure", "OilTemp", "Vibration")
                    if s in {x.name for x in MSG[name].signals}}
        out.append(message(name, encode(name, vals, k), t))
    return out


def sim_available() -> bool:
    try:
        import sim.scenario  # noqa: F401
    except Exception:
        return False
    return True


def healthy_frames(duration_s: float, seed: int = 0) -> list[can.Message]:
    """Healthy ECU traffic: the simulator's healthy scenario where it exists, else steady_frames."""
    if sim_available():
        from sim.scenario import Scenario, run_scenario
        try:
            return list(run_scenario(Scenario(duration_s=duration_s, seed=seed, fault=None)).frames)
        except TypeError:
            pass
    return steady_frames(duration_s, seed)


def new_pipeline(sink=None, config=None) -> Pipeline:
    return Pipeline(DB, config or CFG, sink if sink is not None else CollectingSink(), ts_source="recorded")


def feed(pipeline: Pipeline, frames: Iterable[can.Message]) -> list[can.Message]:
    """Every frame through on_frame (which must never raise); the frames it asked to send."""
    out = []
    for f in frames:
        out.extend(pipeline.on_frame(f))
    pipeline.finish()
    return out


def engine_faults(health: Iterable[dict]) -> list[dict]:
    """Raised fault events that claim an engine fault (anything but a sensor fault)."""
    return [h for h in health if h.get("event") and h["event"]["kind"] == "raised"
            and h["event"]["fault"] != "sensor_fault"]


def raised(health: Iterable[dict]) -> list[dict]:
    return [h for h in health if h.get("event") and h["event"]["kind"] == "raised"]


def frame_key(m: can.Message) -> tuple:
    return (m.arbitration_id, m.is_extended_id, bool(m.is_remote_frame), bool(m.is_error_frame), bool(m.is_fd),
            bytes(m.data))


def mcap_round_trip(frames: list[can.Message], directory: str | Path | None = None):
    """Feed `frames` to a Pipeline logging to a real MCAP file; read it back.

    Returns (pipeline, rx frames read back, tx frames read back, last /gateway/stats, /apu/health records,
    /gateway/events records, reader problems)."""
    from gateway.recording import McapLog
    from gateway.recording.reader import iter_frames, iter_json

    tmp = None
    if directory is None:
        tmp = tempfile.TemporaryDirectory()
        directory = tmp.name
    path = Path(directory) / "rel.mcap"
    try:
        with McapLog(path, metadata={"command": "test_reliability"}) as log:
            p = new_pipeline(log)
            feed(p, frames)
        problems: list = []
        rx, tx = [], []
        for msg, d in iter_frames(path, problems):
            (rx if d == "rx" else tx).append(msg)
        stats = list(iter_json(path, "/gateway/stats", problems))
        health = list(iter_json(path, "/apu/health", problems))
        events = list(iter_json(path, "/gateway/events", problems))
        return p, rx, tx, (stats[-1] if stats else None), health, events, problems
    finally:
        if tmp is not None:
            tmp.cleanup()


def same_frames(fed: list[can.Message], got: list[can.Message]) -> bool:
    return Counter(frame_key(m) for m in fed) == Counter(frame_key(m) for m in got) and len(fed) == len(got)


__all__ = ["DB", "CFG", "MSG", "ECU_IDS", "GW_IDS", "encode", "message", "steady_frames", "healthy_frames",
           "new_pipeline", "feed", "engine_faults", "raised", "frame_key", "mcap_round_trip", "same_frames",
           "sim_available", "math"]
