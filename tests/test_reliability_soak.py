"""False alarms over time (issue 7, item 6): healthy cycles with the default configuration raise no fault.

The long soak (>= 10 operating hours, 240 cycles) is bench/bench_reliability.py
(soak_false_alarms_per_hour); here are a few healthy cycles that pass, and the cycles the soak once found
raising a fault (each fixed by removing its mechanism, see below).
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


# The cycles the soak found raising a fault before the fixes of their mechanisms:
# 1035, 1104: load and bleed steps to a point never seen before at high altitude (74 and 73 kPa, 82-87 kW
#   with 70-99 % bleed; 72 kW with 50 %): the EGT mismatch there is 20-47 K above the one at no load, the
#   health estimates took seconds to converge to it, the reference's lag during the hold looked like
#   egt_overtemp and froze it. Fixed by weighing the hold's evidence less (hold_evidence_weight).
# 1214, 1237: the governor's FuelCommand crossing one 0.5 % step of the DBC's resolution (or two operating
#   points in different steps): fuel_metering jumps by res / cmd (about 0.01) with no fault. Fixed by the
#   fuel_metering dead zone of one command step (fuel_command_resolution_pct).
@pytest.mark.parametrize("seed", [1035, 1104, 1214, 1237])
def test_the_other_soak_cycles_that_raised_a_fault_raise_nothing(seed):
    faults, _ = _cycle(seed)
    assert faults == []
