"""`apugw trend show --json`: every cycle's record and every forecast as structured data, holding the
same numbers as the table `apugw trend show` prints."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from gateway.cli import main
from gateway.config import load_config
from gateway.trend.series import PARAMETERS, forecast_unit
from gateway.trend.store import TrendStore


@pytest.fixture
def store(tmp_path):
    """A unit whose EGT margin falls 3 K per cycle with scatter (a forecast), the rest healthy."""
    rng = np.random.default_rng(7)
    path = tmp_path / "t.sqlite"
    with TrendStore(path) as st:
        for i in range(20):
            rec = {"t": 60.0 + (i % 3), "kind": "run", "egt_margin_k": 150.0 - 3.0 * i + rng.normal(0, 2.0),
                   "oil_pressure_ref_kpa": 330.0 + rng.normal(0, 3.0), "vibration_100_mm_s": 2.0 + rng.normal(0, 0.05),
                   "peak_start_egt_k": 900.0 + rng.normal(0, 8.0), "time_to_95_s": 33.0 + rng.normal(0, 0.05),
                   "alarms": ["egt_overtemp"] if i > 15 else []}
            if i == 4:
                rec["time_to_95_s"] = None               # a log that began after the start
            st.add("SN5", [rec], f"src{i}")
    return path


def _show(store, capsys, *extra):
    capsys.readouterr()
    assert main(["trend", "show", "--unit", "SN5", "--store", str(store), *extra]) == 0
    return capsys.readouterr().out


def test_json_holds_the_table_numbers(store, capsys):
    table = _show(store, capsys)
    view = json.loads(_show(store, capsys, "--json"))
    assert view["unit"] == "SN5" and view["n_cycles"] == 20 and len(view["cycles"]) == 20
    lines = table.splitlines()
    head = lines[1].split()
    cols = list(PARAMETERS)
    assert head == ["cycle", "t"] + cols + ["alarms"]
    rows = [ln.split() for ln in lines[2:22]]
    for row, cyc in zip(rows, view["cycles"]):
        rec = cyc["record"]
        assert int(row[0]) == cyc["cycle"]
        assert float(row[1]) == pytest.approx(rec["t"], abs=0.5)
        for cell, key in zip(row[2:2 + len(cols)], cols):
            if rec.get(key) is None:
                assert cell == "-"
            else:
                assert float(cell) == pytest.approx(rec[key], abs=0.05 + 1e-9), key
        assert row[-1] == (",".join(rec["alarms"]) or "-")
    # the forecast lines: the same limit, cycles left, interval and slope as the records
    fc_lines = {ln.split()[0]: ln for ln in lines if ln.startswith("  ")}
    assert set(fc_lines) == set(view["forecasts"])
    m = view["forecasts"]["egt_margin_k"]
    assert m["status"] == "forecast" and m["method"]["model"] == "linear"
    got = re.search(r"limit >= (\S+) K: (\d+) cycles \((\d+)-(\d+), 90%\), trend (\S+) K/cycle", fc_lines["egt_margin_k"])
    assert got, fc_lines["egt_margin_k"]
    assert float(got[1]) == m["limit"] == 0.0
    assert int(got[2]) == round(m["cycles_left"])
    assert (int(got[3]), int(got[4])) == (round(m["interval"][0]), round(m["interval"][1]))
    assert float(got[5]) == pytest.approx(m["slope_per_cycle"], rel=1e-2)
    assert m["interval"][0] <= m["cycles_left"] <= m["interval"][1]
    # truth: the margin reaches 0 at cycle 50, 31 cycles after the newest
    assert abs(m["cycles_left"] - 31.0) < 6.0
    for key, f in view["forecasts"].items():
        assert f["text"] in fc_lines[key]
        if key != "egt_margin_k":
            assert f["status"] in ("no_trend", "beyond_horizon") and f["cycles_left"] is None


def test_json_forecasts_are_the_forecast_records(store, capsys):
    """Structured values straight from the forecast (no text parsed back)."""
    view = json.loads(_show(store, capsys, "--json"))
    with TrendStore(store) as st:
        runs = st.records("SN5")
    assert [c["record"] for c in view["cycles"]] == runs
    fcs = forecast_unit(load_config(), runs)
    for key, c in fcs.items():
        f = view["forecasts"][key]
        assert f["status"] == c.status and f["n"] == c.n and f["limit"] == c.limit
        assert f["cycles_left"] == c.median and f["interval"] == [c.lo, c.hi]
        assert f["latest"] == next(r[key] for r in reversed(runs) if r.get(key) is not None)
