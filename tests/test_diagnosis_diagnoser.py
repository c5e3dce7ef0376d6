"""The Diagnoser end to end on synthetic measurement vectors from the gateway's own model."""

import dataclasses
import math

import numpy as np
import pytest

from gateway.config import load_config
from gateway.contract import HEALTH_STATES, HYPOTHESES
from gateway.diagnosis import Diagnoser
from gateway.diagnosis.alarms import AlarmLatch
from gateway.diagnosis.baselines import BASELINES
from gateway.estimation.model import ApuModel, ModelParams
from gateway.records import MeasurementVector

SIG = np.array([820.0, 12.4, 18.7, 1.5, 0.25])


def _u(t, extra_cmd=0.0):
    sp = 50500.0 if t > 2 else 43800.0
    return np.array([4.0, sp, 10 + 50 * (sp / 50500) ** 2 + extra_cmd, 60.0, 10.0, 0.0, 288.15, 101.325])


# egt_overtemp: the turbine extracts less work, the governor adds fuel to hold speed (~0.12 kg/h per K of the
# EGT excess the model leaves unexplained, see gateway/diagnosis/signature.py), so FuelCommand rises too
OVERTEMP_KGH_PER_K = 0.12


def _vectors(n, seed=0, fault=None, onset=30.0, stuck_channel=None, egt_k=30.0):
    cfg = load_config()
    model = ApuModel(ModelParams.from_config(cfg["model"]))
    rng = np.random.default_rng(seed)
    x = model.steady_state(_u(0))
    out, frozen = [], None
    for k in range(n):
        t = 0.02 * k
        level = min(1.0, max(0.0, (t - onset) / 2.0))
        extra_cmd = 0.0
        if fault == "egt_overtemp" and t > onset:
            x[5] = egt_k * level
            extra_cmd = OVERTEMP_KGH_PER_K * egt_k * level / model.p.w1
        u = _u(t, extra_cmd)
        x = model.f(x, u, 0.02)
        y = model.h(x) + rng.normal(0, SIG)
        if fault == "egt_sensor_bias" and t > onset:
            y[1] += egt_k                               # a step in the reading only: fuel and true EGT unchanged
        y = np.round(y, 2)
        if stuck_channel is not None and t > onset:
            frozen = y[stuck_channel] if frozen is None else frozen
            y[stuck_channel] = frozen
        out.append(MeasurementVector.from_arrays(t, y, np.ones(5, bool), u, np.ones(8, bool)))
    return out


def test_step_fills_the_interface():
    d = Diagnoser(load_config())
    s = d.step(_vectors(1)[0])
    assert s.state.shape == s.std.shape == (len(s.state_names),)
    assert s.y_pred.shape == s.innovation.shape == s.normalized.shape == s.gated.shape == (5,)
    assert s.posterior.shape == (len(HYPOTHESES),) and abs(s.posterior.sum() - 1) < 1e-12
    assert s.map_hypothesis in HYPOTHESES and s.decision in HYPOTHESES and s.health_state in HEALTH_STATES


def test_healthy_run_stays_normal_and_fault_is_raised_with_its_code():
    d = Diagnoser(load_config())
    healthy = [d.step(m) for m in _vectors(1500, seed=1)]
    assert all(s.health_state == "NORMAL" for s in healthy[250:])
    d = Diagnoser(load_config())
    steps = [d.step(m) for m in _vectors(2500, seed=2, fault="egt_overtemp", onset=30.0)]
    raised = [e for s in steps for e in s.events if e.kind == "raised"]
    assert raised and raised[0].fault == "egt_overtemp" and raised[0].t > 30.0
    assert raised[0].spn == 520193 and raised[0].fmi == 0 and raised[0].occurrence_count == 1
    assert steps[-1].health_state == "CAUTION" and "egt_overtemp" in steps[-1].alarms


def _first_raised(vectors):
    d = Diagnoser(load_config())
    steps = [d.step(m) for m in vectors]
    raised = [e for s in steps for e in s.events if e.kind == "raised"]
    return raised[0].fault if raised else None, steps


@pytest.mark.parametrize("egt_k", [25.0, 45.0])
def test_an_egt_sensor_bias_is_told_from_an_overtemp_by_the_fuel_flow(egt_k):
    # the same EGT rise: with the governor's extra fuel it is an overtemp, without it the sensor
    fault, steps = _first_raised(_vectors(2500, seed=5, fault="egt_overtemp", egt_k=egt_k))
    assert fault == "egt_overtemp"
    fault, steps = _first_raised(_vectors(2500, seed=5, fault="egt_sensor_bias", egt_k=egt_k))
    assert fault == "sensor_fault" and steps[-1].health_state == "SENSOR_FAULT"
    # and the signature says why: fuel_excess stays near 0 for the sensor (about 1.7-3 units for the overtemp)
    from gateway.diagnosis.signature import SIGNATURE_NAMES
    assert abs(steps[-1].signature[SIGNATURE_NAMES.index("fuel_excess")]) < 0.5


def test_stuck_sensor_is_a_sensor_fault_never_an_engine_fault():
    d = Diagnoser(load_config())
    steps = [d.step(m) for m in _vectors(2500, seed=3, stuck_channel=2, onset=30.0)]
    assert steps[-1].health_state == "SENSOR_FAULT"
    assert steps[-1].stuck[2]
    engine = {"egt_overtemp", "oil_pressure_drop", "fuel_flow_anomaly", "high_vibration", "hung_start"}
    assert not engine & set(steps[-1].alarms)


def test_missing_channel_skips_the_update_and_comm_fault_wins():
    d = Diagnoser(load_config())
    vs = _vectors(300, seed=4)
    vs[100:] = [dataclasses.replace(m, valid=m.valid[:1] + (False,) + m.valid[2:], y=m.y[:1] + (math.nan,) + m.y[2:])
                for m in vs[100:]]
    steps = [d.step(m) for m in vs]
    assert np.isnan(steps[-1].innovation[1]) and steps[-1].dof == 4
    assert np.isfinite(steps[-1].state).all()
    assert steps[-1].health_state == "SENSOR_FAULT"          # persistently invalid channel
    d.set_comm_ok(False, vs[-1].t)
    assert d.step(vs[-1]).health_state == "COMM_FAULT"


def test_alarm_hysteresis():
    a = AlarmLatch(raise_s=0.1, clear_s=1.0, clear_probability=0.9)
    faulty = np.array([0.01, 0.99, 0, 0, 0, 0, 0, 0])
    healthy = np.array([0.95, 0.05, 0, 0, 0, 0, 0, 0])
    middling = np.array([0.8, 0.2, 0, 0, 0, 0, 0, 0])
    ev = []
    t = 0.0
    for _ in range(10):
        ev += a.step(t, "egt_overtemp", faulty); t += 0.02
    assert [e.kind for e in ev] == ["raised"] and a.alarms == ("egt_overtemp",)
    for _ in range(200):                                        # below clear level: stays latched
        ev += a.step(t, "healthy", middling); t += 0.02
    assert a.alarms == ("egt_overtemp",)
    for _ in range(60):
        ev += a.step(t, "healthy", healthy); t += 0.02
    assert [e.kind for e in ev] == ["raised", "cleared"] and a.alarms == ()
    for _ in range(10):
        ev += a.step(t, "egt_overtemp", faulty); t += 0.02
    assert ev[-1].occurrence_count == 2


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_baselines_share_the_step_interface(name):
    b = BASELINES[name](load_config())
    steps = [b.step(m) for m in _vectors(200, seed=5)]
    assert all(np.isfinite(s.score) for s in steps)
    assert all(s.decision in HYPOTHESES for s in steps)


def _load_step_vectors(n, seed, egt_jump_k):
    """Steady LOAD; at t = 30 s the load steps 60 -> 90 kW and, as at a point never seen before, the
    unit's EGT mismatch rises by egt_jump_k over 2 s (healthy: it is the operating point's, no fault)."""
    cfg = load_config()
    model = ApuModel(ModelParams.from_config(cfg["model"]))
    rng = np.random.default_rng(seed)

    def u(t):
        v = _u(t)
        v[3] = 60.0 if t < 30.0 else 90.0
        return v
    x = model.steady_state(u(0))
    out = []
    for k in range(n):
        t = 0.02 * k
        x[5] = egt_jump_k * min(max((t - 30.0) / 2.0, 0.0), 1.0)
        x = model.f(x, u(t), 0.02)
        y = np.round(model.h(x) + rng.normal(0, SIG), 2)
        out.append(MeasurementVector.from_arrays(t, y, np.ones(5, bool), u(t), np.ones(8, bool)))
    return out


def _fault_score(vectors, **overrides):
    """(max of 1 - P(healthy), the faults raised) over the run, with [section] key overrides."""
    cfg = load_config()
    for dotted, v in overrides.items():
        sec, key = dotted.split("__")
        cfg[sec][key] = v
    d = Diagnoser(cfg)
    top, raised = 0.0, []
    for m in vectors:
        s = d.step(m)
        top = max(top, 1.0 - float(s.posterior[0]))
        raised += [e.fault for e in s.events if e.kind == "raised"]
    return top, raised


@pytest.mark.parametrize("jump_k", [25.0, 40.0, 60.0])
def test_an_operating_point_step_moving_the_egt_mismatch_is_no_fault(jump_k):
    # soak cycles 1035 and 1104: the reference has to follow the new point's mismatch through the hold
    vectors = _load_step_vectors(3000, 3, jump_k)
    top, raised = _fault_score(vectors)
    assert raised == [] and top < 0.2
    if jump_k == 25.0:   # the former hold (4 s, reference tau 1 s, no discount) ended short of it
        _, raised = _fault_score(vectors, signature__transient_hold_s=4.0, classifier__hold_evidence_weight=1.0,
                                 signature__tau_ref_hold_s=[1.0] * 7)
        assert raised == ["egt_overtemp"]


def test_the_hold_discount_weighs_the_steps_transient_less():
    # 80 K: an EGT move without the governor's fuel has to pass for a sensor fault (a tenth of its prior per
    # direction) since the signature has fuel_excess; the 60 K of the six-component signature's test no longer
    # comes near a fault without the discount either
    vectors = _load_step_vectors(3000, 3, 80.0)
    discounted, _ = _fault_score(vectors)
    full, _ = _fault_score(vectors, classifier__hold_evidence_weight=1.0)
    assert full > 0.2 and discounted < 0.5 * full
