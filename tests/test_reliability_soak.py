"""False alarms over time (issue 7, item 6): healthy cycles with the default configuration raise no fault.

The long soak (>= 10 operating hours, 240 cycles) is bench/bench_reliability.py
(soak_false_alarms_per_hour); here are a few healthy cycles that pass, and the cycles the soak found
raising a fault, as strict xfails, so a fix shows up as XPASS.
"""

from __future__ import annotations

import pytest

from gateway.pipeline import CollectingSink
from test_reliability_helpers import feed, new_pipeline, raised, sim_available

pytestmark = pytest.mark.skipif(not sim_available(), reason="sim.scenario not there")


def _cycle(seed: int):
    from sim.scenario import random_scenario, run_scenario
    frames = run_scenario(random_scenario(seed, duration_s=150.0)).frames
    p = new_pipeline(CollectingSink(keep_frames=False, topics={"/apu/health"}))
    feed(p, frames)
    return [h["event"]["fault"] for h in raised(p.sink.records.get("/apu/health", []))], p


@pytest.mark.parametrize("seed", [1000, 1001])
def test_a_healthy_cycle_raises_no_fault(seed):
    faults, p = _cycle(seed)
    assert faults == []
    assert p.stats.error_total() == 0


def test_the_soak_cycle_that_raised_fuel_flow_anomaly_raises_nothing():
    faults, _ = _cycle(1196)   # fixed by the operating-point reference (353ead2)
    assert faults == []


@pytest.mark.xfail(strict=True, reason=(
    "diagnosis (gateway/diagnosis/*, gateway/data/diagnosis.toml): healthy 150-s cycles of the 10-h soak "
    "that still raise faults with the default configuration: 1035, 1104 (egt_overtemp, unknown, sensor_fault, "
    "oil_pressure_drop), 1214, 1237 (fuel_flow_anomaly)"))
@pytest.mark.parametrize("seed", [1035, 1104, 1214, 1237])
def test_the_other_soak_cycles_that_raised_a_fault_raise_nothing(seed):
    faults, _ = _cycle(seed)
    assert faults == []
