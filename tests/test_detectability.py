"""`apugw evaluate --detectability`: the smallest magnitude detected per fault and onset phase."""

import json

import pytest

from gateway.cli import main
from sim.detectability import DetectProtocol, cells, table, cycle_jobs
from sim.experiment import Protocol


def test_jobs_cover_every_cell_level_unit_and_history_with_one_seed_per_unit():
    dp = DetectProtocol(Protocol(seed=3), levels=(1.0, 2.0), cycles=2, histories=(0, 4),
                        faults=("hung_start", "oil_pressure_drop"), phases=("poweron", "run"))
    assert cells(dp) == [("hung_start", "start"), ("oil_pressure_drop", "poweron"), ("oil_pressure_drop", "run")]
    jobs = cycle_jobs(dp)
    assert len(jobs) == 3 * 2 * 2 * 2
    # the same unit and seed at every level and history of a cell: the ladder compares like with like
    by = {}
    for (f, ph, level, h), spec, hh in jobs:
        assert hh == h and spec.fault == f and spec.phase == ph
        by.setdefault((f, ph, spec.unit), set()).add(spec.seed)
    assert all(len(s) == 1 for s in by.values())
    mags = sorted({spec.magnitude for (f, *_), spec, _ in jobs if f == "oil_pressure_drop"})
    assert mags == [25.0, 50.0]                          # 1x and 2x the low end of its incipient range


def test_table_takes_the_smallest_level_detected_at_the_rate():
    dp = DetectProtocol(levels=(0.5, 1.0, 2.0), cycles=4, histories=(0,), faults=("high_vibration",),
                        phases=("run",), rate=0.75)
    hit = {"detected_t": 50.0, "isolated": "high_vibration"}
    miss = {"detected_t": None, "isolated": None}
    wrong = {"detected_t": 50.0, "isolated": "sensor_fault"}
    rows = table(dp, {("high_vibration", "run", 0.5, 0): [hit, miss, miss, miss],
                      ("high_vibration", "run", 1.0, 0): [hit, hit, wrong, miss],
                      ("high_vibration", "run", 2.0, 0): [hit, hit, hit, hit]})
    (row,) = rows
    assert row["smallest_detected"] == pytest.approx(0.6)      # 1.0 x 0.6 mm/s: 3 of 4 detected
    assert [p["named"] for p in row["levels"]] == [0.25, 0.5, 1.0]


@pytest.mark.slow
def test_detectability_command_finds_a_large_fault_and_not_a_tiny_one(tmp_path):
    out = tmp_path / "det"
    assert main(["evaluate", "--detectability", "--detect-faults", "oil_pressure_drop", "--phases", "poweron",
                 "--detect-levels", "0.02,2.5", "--detect-cycles", "2", "--detect-history", "0",
                 "--duration", "70", "--jobs", "1", "--out", str(out)]) == 0
    d = json.loads((out / "detectability.json").read_text())
    (row,) = d["rows"]
    tiny, large = row["levels"]
    assert large["detected"] == 1.0 and large["named"] == 1.0       # 62.5 kPa at power-on
    assert tiny["detected"] == 0.0                                   # 0.5 kPa: below the healthy spread
    assert row["smallest_detected"] == pytest.approx(62.5)
    assert "oil_pressure_drop | poweron | 0" in (out / "detectability.md").read_text()
    assert main(["evaluate", "--detectability", "--detect-faults", "nope"]) == 2
