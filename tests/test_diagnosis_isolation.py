"""Fault isolation on simulated cycles through the CAN path (issue #6): what tells a biased sensor from a real
change of the same parameter. Cycles of the tuning seeds (110000-110499, never the evaluation's); a cycle's
isolation is the fault named when 1 - P(healthy) first passes beta after the onset, as the evaluation scores it."""

import numpy as np
import pytest

from gateway.config import load_config
from gateway.contract import HYPOTHESES, load_database
from gateway.pipeline import CollectingSink, Pipeline
from sim.scenario import ScenarioRun, random_scenario

FAULT_IDX = [i for i, h in enumerate(HYPOTHESES) if h != "healthy"]


def _isolated(seed, fault, sensor=None, kind=None, beta=0.95):
    """(fault named at detection, the signature then) for one simulated 150 s cycle."""
    kw = {"sensor": sensor, "kind": kind} if sensor else {}
    sc = random_scenario(seed, fault=fault, duration_s=150.0, mismatch=0.03, **kw)
    pipe = Pipeline(load_database(), load_config(), CollectingSink(keep_frames=False, topics=set()),
                    ts_source="recorded")
    hit = []

    def observe(m, step):
        if not hit and m.t >= sc.onset_s and 1.0 - float(step.posterior[0]) >= beta:
            p = step.posterior.tolist()
            hit.append((HYPOTHESES[max(FAULT_IDX, key=p.__getitem__)], step.signature.copy()))

    pipe.observers.append(observe)
    for kind_, item in ScenarioRun(sc):
        if kind_ == "frame":
            pipe.on_frame(item)
    pipe.finish()
    assert hit, f"seed {seed}: {fault} not detected"
    return hit[0]


@pytest.mark.parametrize("seed", [110000, 110003])
def test_a_real_egt_overtemp_is_named_egt_overtemp_and_shows_the_governors_fuel(seed):
    named, sig = _isolated(seed, "egt_overtemp")
    assert named == "egt_overtemp"
    assert sig[-1] > 0.3                               # fuel_excess: the governor added fuel


@pytest.mark.parametrize("seed", [
    pytest.param(110101, marks=pytest.mark.xfail(strict=True, reason=(
        "a regression of the reference from outside the run (issue 16): its fuel_excess spread between units "
        "is too wide to tell a biased EGT sensor from an overtemp, and sensor_fault's prior is split over ten "
        "directions, so the absolute likelihood leans to egt_overtemp"))),
    110109])
def test_an_egt_sensor_bias_is_named_sensor_fault(seed):
    # the six-component signature named both egt_overtemp (no component moved but egt_offset)
    named, sig = _isolated(seed, "sensor_fault", "egt", "bias")
    assert named == "sensor_fault"
    assert abs(sig[-1]) < 0.3                          # no fuel moved


def test_an_oil_pressure_reading_high_is_no_oil_pressure_drop():
    # a positive oil_offset: oil_pressure_drop's one-sided spread leaves it to sensor_fault
    named, sig = _isolated(110400, "sensor_fault", "oil_pressure", "bias")
    assert sig[1] > 0.5 and named == "sensor_fault"


def test_a_real_oil_pressure_drop_is_still_named_oil_pressure_drop():
    named, sig = _isolated(110300, "oil_pressure_drop")
    assert sig[1] < -0.5 and named == "oil_pressure_drop"
