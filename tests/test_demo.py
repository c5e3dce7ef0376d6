"""The demo end to end: ECU frames on a virtual bus, the gateway, the MCAP log read back.

Also: a replay of the demo's log makes the same decisions the live run made.
"""

import json

import pytest

from gateway.cli import main
from gateway.contract import MEASURED, load_database
from gateway.recording.reader import iter_frames, iter_json, summary
from sim.scenario import Scenario, run_scenario

DB = load_database()
DURATION = 100.0
SEED = 5


@pytest.fixture(scope="module")
def demo_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("demo") / "demo.mcap"
    rc = main(["demo", "--duration", str(DURATION), "--seed", str(SEED), "--fault", "oil_pressure_drop",
               "--onset", "50", "--magnitude", "80", "--log", str(path), "-q"])
    assert rc == 0
    return path


def test_every_frame_on_the_bus_is_in_the_log(demo_log):
    expected = run_scenario(Scenario(duration_s=DURATION, seed=SEED, fault="oil_pressure_drop", onset_s=50.0,
                                     magnitude=80.0)).frames
    problems = []
    logged = list(iter_frames(demo_log, problems))
    assert problems == []
    rx = [m for m, d in logged if d == "rx"]
    tx = [m for m, d in logged if d == "tx"]
    assert len(rx) == len(expected) > 10000
    for a, b in zip(rx, expected):
        assert (a.arbitration_id, bytes(a.data), a.timestamp) == (b.arbitration_id, bytes(b.data), pytest.approx(b.timestamp))
    own = {m.frame_id for m in DB.messages if "APU_GW" in m.senders}
    assert tx and all(m.arbitration_id in own for m in tx)
    names = {DB.get_message_by_frame_id(m.arbitration_id).name for m in tx}
    assert {"GW_HealthStatus", "GW_FaultProbabilities", "GW_Estimates", "GW_Heartbeat", "DM1"} <= names
    s = summary(demo_log)
    assert s["complete"] and "apu.dbc" in [a["name"] for a in s["attachments"]]


def test_measurements_equal_what_cantools_decodes_from_the_frames(demo_log):
    latest: dict[str, tuple[float, dict]] = {}
    frames = [m for m, d in iter_frames(demo_log) if d == "rx"]
    records = list(iter_json(demo_log, "/apu/measurement"))
    assert len(records) > 4000
    k = 0
    checked = 0
    for rec in records:
        while k < len(frames) and frames[k].timestamp <= rec["t"] + 1e-9:
            f = frames[k]
            m = DB.get_message_by_frame_id(f.arbitration_id)
            latest[m.name] = (f.timestamp, m.decode(f.data, decode_choices=False))
            k += 1
        for name, msg, sig, _unit in MEASURED:
            v = rec[name]
            if v is None:
                continue
            t_frame, values = latest[msg]
            assert v == pytest.approx(float(values[sig]), abs=1e-9), (rec["t"], name)
            checked += 1
    assert checked > 5 * len(records) * 0.9


def test_replay_makes_the_decisions_the_live_run_made(demo_log, tmp_path, capsys):
    out = tmp_path / "replayed.mcap"
    assert main(["replay", str(demo_log), "--log", str(out)]) == 0
    live = [json.dumps(r, sort_keys=True) for r in iter_json(demo_log, "/apu/health")]
    replayed = [json.dumps(r, sort_keys=True) for r in iter_json(out, "/apu/health")]
    assert live and live == replayed
    printed = capsys.readouterr().out
    raised = [r for r in iter_json(demo_log, "/apu/health") if r["event"] and r["event"]["kind"] == "raised"]
    for r in raised:
        assert r["event"]["fault"] in printed and str(r["event"]["spn"]) in printed


def test_every_json_channel_validates_against_its_schema(demo_log):
    from gateway.recording.reader import schema_violations
    s = summary(demo_log)
    topics = {c["topic"] if isinstance(c, dict) else c for c in s["channels"]}
    for t in ("/can/frames", "/apu/measurement", "/apu/estimate", "/apu/innovation", "/apu/posterior",
              "/apu/health", "/gateway/stats", "/gateway/events", "/sim/truth", "/sim/labels"):
        assert t in str(topics), t
    assert schema_violations(demo_log) == {}
