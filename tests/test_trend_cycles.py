"""Cycle order in the trend store: a cycle key that does not depend on the log's own clock.

Logs whose timestamps start at 0 (the simulator's with t0 = 0, written as candump logs) are ordered as
given (argument order of `apugw trend add`, --cycle N), not by the time inside the log; absolute clocks
by their start; a log added twice counts once."""

from __future__ import annotations

import json
from dataclasses import replace

import can
import pytest

from gateway.cli import main
from gateway.errors import UsageError
from gateway.trend.cycles import CycleKey, log_cycle_key, recorded_start
from gateway.trend.store import TrendStore
from sim.degrade import Degradation, healthy_plan
from sim.scenario import run_scenario


def run(t, v):
    return {"t": t, "kind": "run", "egt_margin_k": v}


def test_relative_clocks_keep_the_order_added(tmp_path):
    st = TrendStore(tmp_path / "t.sqlite")
    # each log's clock starts at 0; the first ran longest, so its record has the largest t
    st.add("SN1", [run(90.0, 1.0)], "a")
    st.add("SN1", [run(60.0, 2.0)], "b")
    st.add("SN1", [run(75.0, 3.0)], "c")
    assert [r["egt_margin_k"] for r in st.records("SN1")] == [1.0, 2.0, 3.0]
    assert [k.basis for _, _, k in st.keyed_records("SN1")] == ["appended"] * 3
    assert st.add("SN1", [run(90.0, 1.0)], "a") == 0            # added twice: counted once
    assert [r["egt_margin_k"] for r in st.records("SN1")] == [1.0, 2.0, 3.0]


def test_given_cycle_numbers_set_the_order(tmp_path):
    st = TrendStore(tmp_path / "t.sqlite")
    st.add("SN1", [run(10.0, 3.0)], "c", key=CycleKey(2, "given"))
    st.add("SN1", [run(50.0, 1.0)], "a", key=CycleKey(0, "given"))
    st.add("SN1", [run(30.0, 2.0)], "b", key=CycleKey(1, "given"))
    st.add("SN1", [run(5.0, 4.0)], "d")                          # no order given: after the newest
    assert [r["egt_margin_k"] for r in st.records("SN1")] == [1.0, 2.0, 3.0, 4.0]
    with pytest.raises(UsageError, match="cycle 1 of SN1 is already b"):
        st.add("SN1", [run(1.0, 9.0)], "e", key=CycleKey(1, "given"))
    # a source already in the store keeps its place whatever key it comes with again
    assert st.add("SN1", [run(50.0, 1.0)], "a", key=CycleKey(9, "given")) == 0
    assert [r["egt_margin_k"] for r in st.records("SN1")] == [1.0, 2.0, 3.0, 4.0]


def test_absolute_clocks_order_by_start_whatever_the_add_order(tmp_path):
    st = TrendStore(tmp_path / "t.sqlite")
    day = 86400.0
    st.add("SN1", [run(1.75e9 + 2 * day, 3.0)], "c")
    st.add("SN1", [run(1.75e9, 1.0)], "a")
    st.add("SN1", [run(1.75e9 + day, 2.0)], "b")
    assert [r["egt_margin_k"] for r in st.records("SN1")] == [1.0, 2.0, 3.0]
    assert {k.basis for _, _, k in st.keyed_records("SN1")} == {"log_start"}


def test_key_rule():
    assert log_cycle_key(1.75e9, given=3) == CycleKey(1.75e9, "log_start")
    assert log_cycle_key(12.0, given=3, recorded_start=1.75e9) == CycleKey(3, "given")
    assert log_cycle_key(0.0, None, 1.75e9) == CycleKey(1.75e9, "recorded_start")
    assert log_cycle_key(0.0, None, None) is None
    assert log_cycle_key(3600.0 * 50, None, 10.0) is None       # a simulator's hour offsets are not a date


def test_schema_1_store_is_migrated(tmp_path):
    import sqlite3
    path = tmp_path / "old.sqlite"
    db = sqlite3.connect(path)
    db.executescript("""
        CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT); INSERT INTO meta VALUES ('schema_version', '1');
        CREATE TABLE units (unit TEXT PRIMARY KEY, first_added REAL NOT NULL);
        CREATE TABLE sources (unit TEXT NOT NULL REFERENCES units(unit), source TEXT NOT NULL, added REAL NOT NULL,
            n_records INTEGER NOT NULL, PRIMARY KEY (unit, source));
        CREATE TABLE records (id INTEGER PRIMARY KEY, unit TEXT NOT NULL REFERENCES units(unit), source TEXT NOT NULL,
            kind TEXT NOT NULL, t REAL NOT NULL, record TEXT NOT NULL, UNIQUE (unit, source, kind, t));
        INSERT INTO units VALUES ('SN1', 1.0);
        INSERT INTO sources VALUES ('SN1', 'a', 100.0, 1), ('SN1', 'b', 200.0, 1);
        INSERT INTO records (unit, source, kind, t, record) VALUES
            ('SN1', 'a', 'run', 90.0, '{"t": 90.0, "kind": "run", "egt_margin_k": 1.0}'),
            ('SN1', 'b', 'run', 60.0, '{"t": 60.0, "kind": "run", "egt_margin_k": 2.0}');
    """)
    db.commit()
    db.close()
    st = TrendStore(path)
    assert [r["egt_margin_k"] for r in st.records("SN1")] == [1.0, 2.0]     # the order they were added in
    st.add("SN1", [run(10.0, 3.0)], "c")
    assert [r["egt_margin_k"] for r in st.records("SN1")] == [1.0, 2.0, 3.0]
    assert st.db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0] == "2"


@pytest.fixture(scope="module")
def zero_clock_logs(tmp_path_factory):
    """Three healthy 60-70 s cycles of one unit as candump logs, each clock starting at 0; the first
    cycle is the longest, so its records' times are the largest."""
    d = tmp_path_factory.mktemp("zero")
    scs = healthy_plan(Degradation("turbine", 0.0, 3, seed=41, duration_s=60.0))
    paths = []
    for i, (sc, dur) in enumerate(zip(scs, (70.0, 60.0, 65.0))):
        res = run_scenario(replace(sc, t0=0.0, duration_s=dur, profile=replace(sc.profile, duration_s=dur)))
        assert res.frames[0].timestamp < 0.1
        p = d / f"cycle{i}.log"
        with can.Logger(str(p)) as log:
            for m in res.frames:
                log.on_message_received(m)
        paths.append((p, sc.profile.inlet_temp_k))
    return paths


def _inlets(store, capsys):
    capsys.readouterr()
    assert main(["trend", "show", "--unit", "SN9", "--store", str(store), "--json"]) == 0
    view = json.loads(capsys.readouterr().out)
    return [round(c["record"]["inlet_temp_k"]) for c in view["cycles"]], view


def test_trend_add_zero_clock_logs_in_argument_order(zero_clock_logs, tmp_path, capsys):
    store = tmp_path / "t.sqlite"
    paths = [str(p) for p, _ in zero_clock_logs]
    truth = [round(tin) for _, tin in zero_clock_logs]
    assert len(set(truth)) == 3
    assert main(["trend", "add", *paths, "--unit", "SN9", "--store", str(store)]) == 0
    assert main(["trend", "add", paths[0], "--unit", "SN9", "--store", str(store)]) == 0
    assert "0 new for SN9" in capsys.readouterr().out                 # added twice: counted once
    got, view = _inlets(store, capsys)
    assert got == truth and view["n_cycles"] == 3
    assert [c["key_basis"] for c in view["cycles"]] == ["appended"] * 3
    ts = [c["record"]["t"] for c in view["cycles"]]
    assert ts[0] > ts[1]                                               # the log's own clock would reorder them


def test_trend_add_with_cycle_numbers(zero_clock_logs, tmp_path, capsys):
    store = tmp_path / "t.sqlite"
    (p0, _), (p1, _), (p2, _) = zero_clock_logs
    assert main(["trend", "add", str(p2), "--cycle", "2", "--unit", "SN9", "--store", str(store)]) == 0
    assert main(["trend", "add", str(p0), str(p1), "--cycle", "0", "--unit", "SN9", "--store", str(store)]) == 0
    got, view = _inlets(store, capsys)
    assert got == [round(t) for _, t in zero_clock_logs]
    assert [c["key"] for c in view["cycles"]] == [0.0, 1.0, 2.0]
    # the same number again for another log: refused, nothing added
    assert main(["trend", "add", str(p2), "--cycle", "0", "--unit", "SN8", "--store", str(store)]) == 0
    assert main(["trend", "add", str(p1), "--cycle", "0", "--unit", "SN8", "--store", str(store)]) == 2
    with pytest.raises(SystemExit) as exc:
        main(["trend", "add", str(p1), "--cycle", "-1", "--unit", "SN8", "--store", str(store)])
    assert exc.value.code == 2


def test_recorded_start_of_an_asc_and_an_mcap(tmp_path):
    asc = tmp_path / "x.asc"
    with can.ASCWriter(str(asc)) as w:
        w.on_message_received(can.Message(timestamp=0.0, arbitration_id=1, data=b"\x00", is_extended_id=False))
    t = recorded_start(asc)
    assert t is not None and t > 1.7e9
    from gateway.recording import McapLog
    mc = tmp_path / "x.mcap"
    with McapLog(mc) as log:
        log.frame(can.Message(timestamp=0.0, arbitration_id=1, data=b"\x00", is_extended_id=False))
    assert recorded_start(mc) == pytest.approx(t, abs=600.0)


def test_add_log_falls_back_on_the_recorded_start(tmp_path):
    """The store's add_log (no order given): zero-clock MCAP logs sit at their recorded start."""
    from gateway.recording import McapLog
    from gateway.trend import schemas
    st = TrendStore(tmp_path / "t.sqlite")
    paths = []
    for i, v in enumerate((1.0, 2.0)):
        p = tmp_path / f"r{i}.mcap"
        with McapLog(p, metadata={"start_time_unix": repr(1.75e9 + 86400.0 * (1 - i))}) as log:
            log.add_channel("/apu/trend", schemas.trend())
            log.frame(can.Message(timestamp=0.0, arbitration_id=1 + i, data=b"\x00", is_extended_id=False))
            log.json("/apu/trend", 60.0, run(60.0, v))
        paths.append(p)
    for p in paths:
        assert st.add_log("SN3", p) == 1
    # r1 was recorded a day before r0: it is the first cycle
    assert [r["egt_margin_k"] for r in st.records("SN3")] == [2.0, 1.0]
    assert {k.basis for _, _, k in st.keyed_records("SN3")} == {"recorded_start"}
