"""Recordings for the player's tests: ECU-like traffic, cantools-encoded on the real DBC.

(No tests here; imported by tests/test_player_*.py and tests/vcan/test_vcan_play.py.)
Until the simulator lands (sim.scenario.run_scenario) the traffic is APU_EngineData1 every
10 ms and APU_EngineData2 every 20 ms, with values that change every frame, E2E protected.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable

import can

from gateway.codec.e2e import protect
from gateway.contract import e2e_data_id, load_database


def ecu_frames(duration_s: float, t0: float = 1000.0, channel: str | None = None,
               dbc_path: str | Path | None = None) -> list[can.Message]:
    """EngineData1 (10 ms) and EngineData2 (20 ms) frames for `duration_s`, in time order."""
    db = load_database(dbc_path)
    m1, m2 = db.get_message_by_name("APU_EngineData1"), db.get_message_by_name("APU_EngineData2")
    frames: list[can.Message] = []
    n = int(round(duration_s / 0.010))
    for k in range(n):
        t = t0 + k * 0.010
        x = k / max(n - 1, 1)
        sig1 = {"CRC": 0, "Counter": k % 16, "RotorSpeed": 10000 + 40000 * x, "EGT": 600 + 200 * math.sin(3 * x),
                "FuelFlow": 40 + 60 * x}
        frames.append(_frame(m1, sig1, t, channel))
        if k % 2 == 0:
            sig2 = {"CRC": 0, "Counter": (k // 2) % 16, "OilPressure": 150 + 250 * x, "OilTemp": 40 + 50 * x,
                    "Vibration": 1 + 5 * x * x}
            frames.append(_frame(m2, sig2, t + 0.001, channel))
    frames.sort(key=lambda m: m.timestamp)
    return frames


def _frame(msg_def, signals: dict, t: float, channel: str | None) -> can.Message:
    payload = bytearray(msg_def.encode(signals, strict=False))
    data_id = e2e_data_id(msg_def)
    if data_id is not None:
        payload = protect(payload, data_id, signals["Counter"])
    return can.Message(timestamp=t, arbitration_id=msg_def.frame_id, is_extended_id=msg_def.is_extended_frame,
                       data=bytes(payload), channel=channel, is_rx=True)


def write_recording(path: str | Path, frames: Iterable[can.Message]) -> Path:
    """Write frames with python-can's writer for the suffix (.log .asc .blf .trc .csv)."""
    path = Path(path)
    with can.Logger(str(path)) as writer:
        for m in frames:
            writer.on_message_received(m)
    return path


def recorded_scenario(duration_s: float, dbc_path: str | Path | None = None) -> list[can.Message]:
    """A short recorded ECU scenario: the simulator's (sim.scenario.run_scenario) once it exists,
    else `ecu_frames` (EngineData1/2 encoded here)."""
    try:
        from sim.scenario import Scenario, run_scenario
    except ImportError:
        return ecu_frames(duration_s, dbc_path=dbc_path)
    frames = list(run_scenario(Scenario(duration_s=max(duration_s, 1.0), seed=7)).frames)  # it runs >= 1 s
    return [m for m in frames if m.timestamp - frames[0].timestamp < duration_s]
