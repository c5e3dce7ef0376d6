"""`apugw fleet`: many units' recorded cycles on a Dask cluster give the trend store and the fault history
one serial pass of `apugw replay --unit` gives, row for row; a damaged log is reported and skipped, the
rest go on.

The logs are simulated cycles (bench ECU, 60-120 s) of three units, one of them degrading, one with an
EGT over-temperature raised and cleared, and one log damaged in the middle. The clusters are real: a
LocalCluster, and a `dask scheduler` and a `dask worker` started as processes on 127.0.0.1 (ephemeral
ports, found through the scheduler file).
"""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import socket
import sqlite3
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gateway.cli import main

distributed = pytest.importorskip("distributed")

pytestmark = pytest.mark.slow


def _quiet(argv) -> tuple[int, str]:
    """main(argv) with its stdout captured (stderr left to pytest)."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(argv)
    return rc, buf.getvalue()


def store_rows(path: Path) -> dict:
    """Everything in a trend store but the wall-clock times at which rows were added."""
    db = sqlite3.connect(str(path))
    try:
        return {"units": db.execute("SELECT unit FROM units ORDER BY unit").fetchall(),
                "sources": db.execute("SELECT unit, source, n_records FROM sources ORDER BY unit, source").fetchall(),
                "records": db.execute("SELECT id, unit, source, kind, t, record FROM records ORDER BY id").fetchall()}
    finally:
        db.close()


def history_rows(path: Path) -> dict:
    """Everything in a fault history `apugw replay --unit` writes (the fleet's log sources aside)."""
    db = sqlite3.connect(str(path))
    try:
        return {t: db.execute(f"SELECT * FROM {t} ORDER BY {o}").fetchall() for t, o in
                (("events", "id"), ("codes", "unit, fault"), ("freeze_frames", "unit, fault"),
                 ("cycles", "unit, cycle"))}
    finally:
        db.close()


def _damage_a_chunk(path: Path) -> None:
    """Zero 64 bytes inside the compressed data of the first chunk past the middle of the file (a
    message index there would not do: the sequential reader does not need it, nothing is lost)."""
    data = bytearray(path.read_bytes())
    pos = 8
    while pos < len(data) - 8:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == 0x06 and pos > len(data) // 2:                # Chunk
            mid = pos + 9 + length // 2
            data[mid:mid + 64] = bytes(64)
            path.write_bytes(bytes(data))
            return
        pos += 9 + length
    raise AssertionError(f"{path}: no chunk past the middle")


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """logs/SN1 (3 degrading cycles), logs/SN2 (healthy, then an EGT over-temperature), logs/SN3 (healthy,
    then a copy damaged in the middle); and the serial pass: `apugw replay --unit` over the good logs.

    The fault history's serial pass gives each replay a trend store of its own: the fleet diagnoses each
    log as a new unit (its tasks run at once), so the replay's reference is not narrowed by the unit's
    healthy history either; the fault history is the one file, written log after log."""
    root = tmp_path_factory.mktemp("fleet")
    logs = root / "logs"
    assert main(["sim", "--cycles", "3", "--degrade", "bearing", "--rate", "1.0", "--duration", "60", "--seed", "5",
                 "--scatter", "0", "-o", str(logs / "SN1" / "c_{cycle:02d}.mcap")]) == 0
    assert main(["sim", "--duration", "60", "--seed", "21", "-o", str(logs / "SN2" / "cycle_09.mcap")]) == 0
    assert main(["sim", "--duration", "120", "--seed", "3", "--fault", "egt_overtemp", "--onset", "40",
                 "--magnitude", "60", "--ramp", "10", "-o", str(logs / "SN2" / "cycle_10.mcap")]) == 0
    assert main(["sim", "--duration", "60", "--seed", "31", "-o", str(logs / "SN3" / "cycle_01.mcap")]) == 0
    bad = logs / "SN3" / "cycle_02.mcap"
    shutil.copy(logs / "SN3" / "cycle_01.mcap", bad)
    _damage_a_chunk(bad)
    good = sorted(p for p in logs.rglob("*.mcap") if p != bad)
    serial = root / "serial.sqlite"
    faults = root / "serial-faults.sqlite"
    raised: dict[str, set] = {}
    for i, p in enumerate(good):                                   # path order: each unit's cycle order
        rc, out = _quiet(["replay", str(p), "--unit", p.parent.name, "--store", str(serial), "--json",
                          "--history", str(root / "scratch-faults.sqlite")])
        assert rc == 0
        for line in out.splitlines():
            ev = json.loads(line).get("event")
            if ev and ev["kind"] == "raised":
                raised.setdefault(p.parent.name, set()).add(ev["fault"])
        assert _quiet(["replay", str(p), "--unit", p.parent.name, "--store", str(root / f"scratch-{i}.sqlite"),
                       "--history", str(faults)])[0] == 0
    rows = history_rows(faults)
    assert [r for r in rows["events"] if r[4] == "raised"]          # the history is not empty
    assert max(r[4] for r in rows["codes"]) >= 2                    # a count carried from one log to the next
    return {"root": root, "logs": logs, "bad": bad, "good": good, "serial": serial, "raised": raised,
            "faults": faults}


def _check_fleet_output(fleet, rc: int, out: str, store: Path, history: Path) -> dict:
    assert rc == 1                                                 # one log failed
    report = json.loads(out)
    assert [f["path"] for f in report["failed"]] == [str(fleet["bad"].resolve())]
    assert "damaged log" in report["failed"][0]["reason"] and "byte" in report["failed"][0]["reason"]
    assert report["logs"] == len(fleet["good"]) + 1 and report["ok"] == len(fleet["good"])
    assert store_rows(store) == store_rows(fleet["serial"])        # the serial pass, row for row
    assert history_rows(history) == history_rows(fleet["faults"])   # the fault history too
    units = {u["unit"]: u for u in report["units"]}
    assert set(units) == {"SN1", "SN2", "SN3"}
    assert units["SN3"]["failed"] == 1 and units["SN3"]["logs"] == 1
    db = sqlite3.connect(str(fleet["faults"]))
    for name, u in units.items():                                  # the faults the serial replays raised
        assert set(u["active_faults"]) | set(u["previous_faults"]) == fleet["raised"].get(name, set())
        assert u["cycles"] == sum(1 for p in fleet["good"] if p.parent.name == name)
        codes = db.execute("SELECT fault FROM codes WHERE unit = ?", (name,)).fetchall()
        assert sorted(u["active_faults"] + u["previous_faults"]) == sorted(c[0] for c in codes)   # the history's
    db.close()
    return report


def test_fleet_on_a_local_cluster_equals_the_serial_replays(fleet, tmp_path):
    store, history = tmp_path / "fleet.sqlite", tmp_path / "faults.sqlite"
    png = tmp_path / "fleet.png"
    rc, out = _quiet(["fleet", str(fleet["logs"]), "--store", str(store), "--history", str(history), "--workers", "2",
                      "--json", "--png", str(png)])
    report = _check_fleet_output(fleet, rc, out, store, history)
    assert report["workers"] == 2
    assert "egt_overtemp" in fleet["raised"].get("SN2", set())     # the fixture does show a fault
    assert png.stat().st_size > 10000
    # the same logs again: nothing new (the store's source keys are the replay's), no fault counted twice
    rc, out = _quiet(["fleet", str(fleet["logs"] / "SN2"), "--store", str(store), "--history", str(history),
                      "--workers", "1", "--json"])
    assert rc == 0 and json.loads(out)["new_records"] == {"SN2": 0}
    assert store_rows(store) == store_rows(fleet["serial"])
    assert history_rows(history) == history_rows(fleet["faults"])


@pytest.fixture(scope="module")
def scheduler_and_worker(tmp_path_factory):
    """`dask scheduler` and one `dask worker` as processes on 127.0.0.1, ephemeral ports; the address."""
    tmp_path = tmp_path_factory.mktemp("dask")
    sched_file = tmp_path / "scheduler.json"
    procs = []
    try:
        procs.append(subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
                                       "--no-dashboard", "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(sched_file)], cwd=tmp_path,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        deadline = time.monotonic() + 120
        while not sched_file.exists():
            assert procs[0].poll() is None, "dask scheduler exited"
            assert time.monotonic() < deadline, "dask scheduler wrote no scheduler file"
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        procs.append(subprocess.Popen([sys.executable, "-m", "dask", "worker", address, "--nthreads", "1",
                                       "--nworkers", "1", "--no-dashboard", "--dashboard-address", "127.0.0.1:0",
                                       "--host", "127.0.0.1",
                                       "--local-directory", str(tmp_path / "worker")], cwd=tmp_path,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        with distributed.Client(address, timeout=60) as c:
            c.wait_for_workers(1, timeout=120)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)


def test_fleet_on_a_scheduler_and_worker_processes(fleet, scheduler_and_worker, tmp_path):
    store, history = tmp_path / "fleet.sqlite", tmp_path / "faults.sqlite"
    rc, out = _quiet(["fleet", str(fleet["logs"]), "--store", str(store), "--history", str(history),
                      "--scheduler", scheduler_and_worker, "--json"])
    assert _check_fleet_output(fleet, rc, out, store, history)["workers"] == 1
    # --unit-from meta: a log the gateway recorded with --unit carries it; the simulator's logs do not
    recorded = tmp_path / "recorded.mcap"
    serial = tmp_path / "serial-meta.sqlite"
    assert _quiet(["replay", str(fleet["good"][0]), "--log", str(recorded), "--unit", "SN77",
                   "--store", str(tmp_path / "scratch.sqlite"), "--history", str(tmp_path / "scratch-f.sqlite")])[0] == 0
    assert _quiet(["replay", str(recorded), "--unit", "SN77", "--store", str(serial),
                   "--history", str(tmp_path / "serial-f.sqlite")])[0] == 0
    meta_store = tmp_path / "meta.sqlite"
    rc, out = _quiet(["fleet", str(recorded), str(fleet["good"][1]), "--unit-from", "meta", "--store",
                      str(meta_store), "--history", str(tmp_path / "meta-faults.sqlite"),
                      "--scheduler", scheduler_and_worker, "--json"])
    report = json.loads(out)
    assert rc == 1 and [u["unit"] for u in report["units"]] == ["SN77"]
    assert [f["path"] for f in report["failed"]] == [str(fleet["good"][1].resolve())]
    assert "no unit in the log's metadata" in report["failed"][0]["reason"]
    assert store_rows(meta_store) == store_rows(serial)


def test_results_written_in_cycle_order_whatever_order_they_arrive_in(fleet, tmp_path):
    """The client's writer, fed the workers' results last first, fills the store and the fault history
    as the serial pass."""
    from gateway.faults import FaultCatalogue
    from gateway.fleet.client import OrderedWriter, find_logs, make_tasks, run_serial
    from gateway.fleet.history import FleetFaultHistory
    from gateway.trend.store import TrendStore
    order = tuple(e.name for e in FaultCatalogue.default())
    tasks = make_tasks(find_logs([str(fleet["logs"])]), "dir")
    assert [Path(t.path) for t in tasks] == sorted(p.resolve() for p in fleet["logs"].rglob("*.mcap"))
    with TrendStore(tmp_path / "a.sqlite") as a, FleetFaultHistory(tmp_path / "fa.sqlite", order) as fa:
        results = run_serial(tasks, a, fault_history=fa).results
    assert store_rows(tmp_path / "a.sqlite") == store_rows(fleet["serial"])
    assert history_rows(tmp_path / "fa.sqlite") == history_rows(fleet["faults"])
    with TrendStore(tmp_path / "b.sqlite") as b, FleetFaultHistory(tmp_path / "fb.sqlite", order) as fb:
        w = OrderedWriter(tasks, b, fb)
        for i, r in enumerate(reversed(results)):
            w.arrived(r)
            assert len(w.run.results) == (len(results) if i == len(results) - 1 else 0)
    assert store_rows(tmp_path / "b.sqlite") == store_rows(fleet["serial"])
    assert history_rows(tmp_path / "fb.sqlite") == history_rows(fleet["faults"])


def test_fleet_table_worst_margin_is_the_nearest_limit(fleet):
    from gateway.config import load_config
    from gateway.fleet.table import fleet_table, margin_fraction
    from gateway.trend.series import PARAMETERS
    from gateway.trend.store import TrendStore
    cfg = load_config()
    with TrendStore(fleet["serial"]) as s:
        runs = {u: s.records(u, "run") for u in s.units()}
    from gateway.fleet.task import LogResult
    results = [LogResult(path=str(p), unit=p.parent.name, source="x") for p in fleet["good"]]
    rows = fleet_table(cfg, results, runs)
    assert [r.sort_key() for r in rows] == sorted(r.sort_key() for r in rows)
    checked = 0
    for r in rows:
        latest = {}                                                 # each parameter's newest known value
        for rec in runs[r.unit]:
            latest.update({k: rec[k] for k in PARAMETERS if rec.get(k) is not None})
        margins = {k: margin_fraction(k, v, cfg) for k, v in latest.items()}
        if r.cycles_to_limit is None:                               # no forecast: the smallest margin
            assert r.worst_parameter == min(margins, key=margins.get)
            assert r.margin_fraction == min(margins.values())
            checked += 1
        if "oil_pressure_ref_kpa" in latest:                        # (P - limit) / limit, by hand
            lim = cfg["trend"]["limits"]["oil_pressure_min_kpa"]
            assert margins["oil_pressure_ref_kpa"] == pytest.approx((latest["oil_pressure_ref_kpa"] - lim) / lim)
    assert checked


def test_natural_cycle_order_and_usage_errors(tmp_path, capsys):
    from gateway.fleet.client import find_logs
    for name in ("c_10.mcap", "c_9.mcap", "c_100.mcap"):
        (tmp_path / "SN1").mkdir(exist_ok=True)
        (tmp_path / "SN1" / name).write_bytes(b"x")
    assert [p.name for p in find_logs([str(tmp_path)])] == ["c_9.mcap", "c_10.mcap", "c_100.mcap"]
    assert main(["fleet", str(tmp_path / "missing")]) == 2
    assert "missing: no such file or folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["fleet", str(tmp_path / "empty")]) == 2
    assert "no .mcap logs" in capsys.readouterr().err
    assert main(["fleet", str(tmp_path), "--workers", "0"]) == 2
    assert main(["fleet", str(tmp_path), "--scheduler", "10.0.0.5"]) == 2
    assert "tcp://HOST:PORT" in capsys.readouterr().err
    with socket.socket() as s:                                     # a free port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert main(["fleet", str(tmp_path / "SN1"), "--scheduler", f"tcp://127.0.0.1:{port}",
                 "--store", str(tmp_path / "t.sqlite"), "--history", str(tmp_path / "f.sqlite")]) == 2
    assert f"tcp://127.0.0.1:{port}: no Dask scheduler answers there" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:                          # --workers and --scheduler exclude each other
        main(["fleet", str(tmp_path), "--workers", "1", "--scheduler", "tcp://127.0.0.1:1"])
    assert exc.value.code == 2


def test_evaluate_on_dask_equals_the_serial_run(tmp_path, scheduler_and_worker):
    """The evaluation's cycles on the Dask engine (a local cluster of 2, and the scheduler and worker
    processes) give the serial run's results."""
    common = ["evaluate", "--cycles", "3", "--faulty", "1", "--duration", "40", "--seed", "11", "--no-figures",
              "--units", "2", "--history", "1"]
    assert _quiet(common + ["--jobs", "1", "--out", str(tmp_path / "serial")])[0] == 0
    assert _quiet(common + ["--jobs", "2", "--executor", "dask", "--out", str(tmp_path / "local")])[0] == 0
    assert _quiet(common + ["--scheduler", scheduler_and_worker, "--out", str(tmp_path / "cluster")])[0] == 0
    a, b, c = (json.loads((tmp_path / d / "results.json").read_text()) for d in ("serial", "local", "cluster"))
    assert a.pop("wall_s") > 0 and b.pop("wall_s") > 0 and c.pop("wall_s") > 0
    assert len(a["cycles"]) == 3 and a == b == c
