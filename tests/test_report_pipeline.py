"""The report and the monitor on what the real gateway writes: ECU frames (cantools-encoded) replayed
through `apugw replay`, then `apugw report` on its log, and MonitorState fed with every frame of the log
(the gateway's own GW_* / DM1 / BAM frames included)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gateway.cli import main
from gateway.monitor import MonitorState
from gateway.recording import McapLog
from gateway.recording.reader import iter_frames, iter_json
from gateway.report import build_report
from test_monitor_state import frame

STEP_AT = 15.0


def ecu_frames(duration: float = 30.0, seed: int = 1, egt_step: float = 80.0, oil_step: float = 60.0):
    """Steady running at 100 % speed with the paper's raw noise; EGT up and oil pressure down from STEP_AT."""
    rng = np.random.default_rng(seed)
    out, counters = [], {}

    def put(name, vals, t):
        c = counters.get(name, 0)
        counters[name] = c + 1
        out.append(frame(name, vals, t, c & 15))

    for k in range(int(duration / 0.01)):
        t = round(k * 0.01, 6)
        late = t >= STEP_AT
        put("APU_EngineData1", {"RotorSpeed": 50500 + 800 * rng.standard_normal(),
                                "EGT": 900 + egt_step * late + 12 * rng.standard_normal(),
                                "FuelFlow": 120 + 2 * rng.standard_normal()}, t)
        if k % 2 == 0:
            put("APU_EngineData2", {"OilPressure": 350 - oil_step * late + 18 * rng.standard_normal(), "OilTemp": 85,
                                    "Vibration": 4 + 0.3 * rng.standard_normal()}, t)
        if k % 5 == 0:
            put("APU_Control", {"Mode": 3, "StarterOn": 0, "SpeedSetpoint": 50500, "FuelCommand": 60,
                                "GeneratorLoad": 20, "BleedDemand": 0}, t)
        if k % 10 == 0:
            put("APU_Ambient", {"InletTemp": 288.15, "AmbientPressure": 101.3}, t)
    return out


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    d = tmp_path_factory.mktemp("pipeline")
    src, out = d / "ecu.mcap", d / "gateway.mcap"
    frames = ecu_frames()
    with McapLog(src) as log:
        for m in frames:
            log.frame(m, "rx", "recorded")
    assert main(["replay", str(src), "--log", str(out)]) == 0
    return {"dir": d, "log": out, "n_frames": len(frames)}


def test_report_on_the_gateways_log(replayed):
    r = build_report(replayed["log"], replayed["dir"] / "report")
    text = Path(r["summary"]).read_text()
    assert f"{replayed['n_frames']} received" in text
    assert {"rotor_speed", "egt", "oil_pressure", "posteriors", "nis"} <= set(r["figures"])
    events = [h for h in iter_json(replayed["log"], "/apu/health") if h.get("event")]
    assert len(r["events"]) == len(events)
    for h in events:
        e = h["event"]
        assert (f"| {h['t'] - r['t0']:.2f} | {e['kind']} | {e['fault']} | {e['spn']} | {e['fmi']} | "
                f"{e['occurrence_count']} |") in text


def test_monitor_reads_the_gateways_frames(replayed):
    s = MonitorState()
    tx = 0
    for msg, direction in iter_frames(replayed["log"]):
        s.update(msg)
        tx += direction == "tx"
    assert tx > 0 and not s.errors, s.errors                 # the gateway's frames decode cleanly
    # the codes on the bus are the faults latched at the end of the log's /apu/health
    latched: dict[str, tuple[int, int]] = {}
    for h in iter_json(replayed["log"], "/apu/health"):
        e = h.get("event")
        if e and e["kind"] == "raised":
            latched[e["fault"]] = (e["spn"], e["fmi"])
        elif e and e["kind"] == "cleared":
            latched.pop(e["fault"], None)
    assert {(d.spn, d.fmi) for d in s.dtcs} == set(latched.values())
    if len(latched) >= 2:                                    # more than one code: the gateway used BAM
        assert s.messages["TP_DT"].count > 0
    last_health = list(iter_json(replayed["log"], "/apu/health"))[-1]
    text = "\n".join(s.render(100))
    assert f"health {last_health['health_state']}" in text
    assert abs(sum(s.posterior.values()) - 1.0) < 1e-3
