"""TrendMonitor in the real pipeline: /apu/trend and /apu/forecast in an MCAP log that validates,
an in-run forecast of a growing fault, and the `apugw trend` / `apugw sim --cycles` commands."""

from __future__ import annotations

import math

import pytest

from gateway.cli import main
from gateway.config import load_config
from gateway.contract import load_database
from gateway.pipeline import Pipeline
from gateway.recording import McapLog
from gateway.recording.reader import iter_json
from gateway.trend.store import TrendStore
from sim.scenario import Scenario, ScenarioRun


@pytest.fixture(scope="module")
def vib_log(tmp_path_factory):
    """A 150 s cycle with a bearing fault growing from 50 s, through the pipeline into an MCAP log."""
    path = tmp_path_factory.mktemp("trend") / "vib.mcap"
    cfg = load_config()
    sc = Scenario(duration_s=150, seed=4, fault="high_vibration", onset_s=50.0, ramp_s=90.0, magnitude=3.0)
    with McapLog(path) as log:
        pipe = Pipeline(load_database(), cfg, log, listen_only=True)
        mon = pipe.trend  # the pipeline's own trend monitor
        for kind, obj in ScenarioRun(sc):
            if kind == "frame":
                pipe.on_frame(obj)
        pipe.finish()
    return path, mon


def test_trend_records_in_the_log(vib_log):
    path, mon = vib_log
    recs = list(iter_json(path, "/apu/trend"))
    assert [r["kind"] for r in recs] == ["start", "run"]
    start, run = recs
    assert start["start_complete"] is True and 25.0 < start["time_to_95_s"] < 45.0
    assert 500.0 < start["peak_start_egt_k"] < 1100.0
    assert run["end"] == "shutdown" and run["steady_s"] > 20.0
    assert 0.9 < run["theta"] < 1.2 and run["egt_margin_k"] > 50.0
    # the bearing fault shows in vibration at 100 % (the healthy unit is about 2 mm/s)
    assert run["vibration_100_mm_s"] > 2.5
    assert set(run["health"]) >= {"egt_offset", "oil_offset", "vib_excess"}
    assert all(v["std"] > 0 for v in run["health"].values())
    assert "high_vibration" in run["alarms"]
    import jsonschema
    from gateway.trend import schemas
    for r in recs:
        jsonschema.validate(r, schemas.trend())
    for r in iter_json(path, "/apu/forecast"):
        jsonschema.validate(r, schemas.forecast())


def test_in_run_forecast_of_a_growing_fault(vib_log):
    path, mon = vib_log
    fc = list(iter_json(path, "/apu/forecast"))
    assert fc and all(f["fault"] == "high_vibration" and f["parameter"] == "vib_excess" for f in fc)
    ts = [f["t"] for f in fc]
    assert all(b - a >= 0.99 for a, b in zip(ts, ts[1:]))            # at most once a second
    growing = [f for f in fc if f["status"] == "growing"]
    assert len(growing) >= 10
    late = [f for f in growing if f["t"] > 100.0]
    assert late
    f = late[0]
    # truth: 3 mm/s over a 90 s ramp = 0.033 mm/s per s
    assert 0.02 < f["growth_rate_per_s"] < 0.05 and f["growth_rate_std"] > 0
    assert f["time_to_limit_lo_s"] <= f["time_to_limit_s"] <= f["time_to_limit_hi_s"]
    # the limit is 5 mm/s at 100 %; the fault reaches it at about t = 50 + 90 * (5 - 2.07) / 3 = 138 s
    assert abs((f["t"] + f["time_to_limit_s"]) - 138.0) < 20.0
    # the timeline's events are forecast records: the first, then a change of verdict or of > 20 %
    ev = mon.events()
    assert ev and all(e.fault == "high_vibration" and e.status != "settling" for e in ev)
    by_t = {f["t"]: f for f in fc}
    for e in ev:
        assert e.time_to_limit_s == by_t[e.t]["time_to_limit_s"] and e.magnitude == by_t[e.t]["magnitude"]
    grow = [e for e in ev if e.status == "growing"]
    assert grow and f"limit in {grow[0].time_to_limit_s:.0f} s" in grow[0].text()
    for a, b in zip(grow, grow[1:]):
        assert abs(b.time_to_limit_s - a.time_to_limit_s) > 0.2 * a.time_to_limit_s


def test_replay_timeline_shows_the_forecast_events(vib_log, capsys):
    path, mon = vib_log
    capsys.readouterr()
    assert main(["replay", str(path)]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if "forecast high_vibration" in ln]
    # the same frames through the same pipeline: the monitor's events, formatted, in time order
    assert [ln.split(" s  ", 1)[1] for ln in lines] == [e.text() for e in mon.events()]
    assert any("limit in" in ln for ln in lines)


def test_sim_cycles_then_trend_add_and_show(tmp_path, capsys):
    out = tmp_path / "deg"
    assert main(["sim", "--cycles", "2", "--degrade", "bearing", "--rate", "0.3", "--duration", "60",
                 "--seed", "2", "--scatter", "0", "-o", str(out / "c_{cycle:02d}.mcap")]) == 0
    logs = sorted(out.glob("c_*.mcap"))
    assert [p.name for p in logs] == ["c_00.mcap", "c_01.mcap"]
    labels = [next(iter_json(p, "/sim/labels")) for p in logs]
    deg = [lab["degradation"] for lab in labels]
    assert [d["cycle"] for d in deg] == [0, 1]
    assert labels[1]["fault"] == "high_vibration" and labels[1]["onset_s"] == 0.0 and labels[1]["magnitude"] == 0.3
    assert deg[0]["true_cycles_to_limit"] - deg[1]["true_cycles_to_limit"] == pytest.approx(1.0)
    assert labels[1]["t0"] > labels[0]["t0"]
    store = tmp_path / "t.sqlite"
    assert main(["trend", "add", *map(str, logs), "--unit", "SN7", "--store", str(store)]) == 0
    assert main(["trend", "add", str(logs[0]), "--unit", "SN7", "--store", str(store)]) == 0
    text = capsys.readouterr().out
    assert "0 new for SN7" in text
    runs = TrendStore(store).records("SN7")
    assert len(runs) == 2                                           # the log added twice counts once
    vib = [r["vibration_100_mm_s"] for r in runs]
    assert all(v is not None and math.isfinite(v) for v in vib) and vib[1] > vib[0] + 0.15
    png = tmp_path / "trend.png"
    assert main(["trend", "show", "--unit", "SN7", "--store", str(store), "--png", str(png)]) == 0
    text = capsys.readouterr().out
    assert "vibration_100_mm_s" in text and "cycles to limit" in text
    assert png.stat().st_size > 10000


def test_trend_usage_errors(tmp_path):
    assert main(["trend", "show", "--unit", "SN7", "--store", str(tmp_path / "none.sqlite")]) == 2
    assert main(["trend", "add", str(tmp_path / "missing.mcap"), "--unit", "SN7", "--store",
                 str(tmp_path / "t.sqlite")]) == 2
    assert main(["sim", "--cycles", "3", "--degrade", "bearing", "-o", str(tmp_path)]) == 2      # no --rate
    assert main(["sim", "--cycles", "3", "--degrade", "bearing", "--rate", "1", "-o", str(tmp_path / "x.mcap")]) == 2
