"""The reference from outside the run (gateway/diagnosis/reference.py): faults at power-on, in the start,
and carried over from a unit's previous cycle are found; its likelihood equals the dense Gaussian mixture.

The first three fail on the diagnosis that learned its reference in the run under test only (issue 16).
"""

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from gateway.config import load_config
from gateway.contract import HYPOTHESES, load_database
from gateway.diagnosis.reference import (AbsoluteLikelihood, CycleReference, StartCoordinate, TypeReference,
                                         UnitHistory, fault_directions, fuse)
from gateway.pipeline import CollectingSink, Pipeline
from gateway.trend.unit_reference import UnitReferenceStore, load_history, remember_cycle
from sim.degrade import unit_type_file
from sim.faults import ONSET_PHASES, RAMP_RANGES, onset_in_phase
from sim.scenario import Scenario, ScenarioRun, resolve

DB = load_database()


def run(sc: Scenario, cfg=None, history=None):
    """(raised events as (t, fault), the pipeline) of one scenario through the gateway."""
    cfg = cfg or load_config()
    pipe = Pipeline(DB, cfg, CollectingSink(keep_frames=False, topics=set()), ts_source="recorded",
                    listen_only=True, trend=False, unit_history=history)
    raised = []

    def observe(m, step):
        raised.extend((m.t, e.fault) for e in step.events if e.kind == "raised")

    pipe.observers.append(observe)
    for kind, item in ScenarioRun(sc):
        if kind == "frame":
            pipe.on_frame(item)
    pipe.finish()
    return raised, pipe


def test_the_shipped_configuration_has_a_calibrated_reference():
    ref = TypeReference.from_config(load_config()["reference"])
    assert ref.calibrated
    assert len(ref.start_mean) >= 5
    assert (ref.sigma_unit > 0).all()


@pytest.mark.slow
def test_a_fault_present_at_power_on_is_found():
    raised, _ = run(Scenario(duration_s=70, seed=5, fault="oil_pressure_drop", magnitude=60, onset_s=0, ramp_s=0))
    assert raised and raised[0][1] == "oil_pressure_drop", raised
    healthy, _ = run(Scenario(duration_s=70, seed=5))
    assert healthy == []


@pytest.mark.slow
def test_a_fault_that_begins_in_the_start_is_found():
    raised, _ = run(Scenario(duration_s=70, seed=5, fault="oil_pressure_drop", magnitude=60, onset_s=15, ramp_s=2))
    assert raised and raised[0][1] == "oil_pressure_drop", raised
    assert raised[0][0] < 50.0                           # in the start or as soon as it is over


@pytest.mark.slow
def test_a_fault_carried_over_is_named_in_every_cycle_and_never_joins_the_history(tmp_path):
    """One unit (a drawn unit file), its store on disk: two healthy cycles make its history; then the
    same fault, there from power-on, in two cycles in a row: named in both, neither added."""
    store = tmp_path / "trend.sqlite"
    unit = str(unit_type_file("apu131", 0.03, 4242))
    cfg = load_config()
    for seed in (7000, 7001):
        raised, pipe = run(Scenario(duration_s=70, seed=seed, apu_type=unit, mismatch=0.0), cfg,
                           load_history(store, "SN1"))
        assert raised == []
        assert "added" in remember_cycle(store, "SN1", f"cycle-{seed}", pipe.diagnoser)
    for seed in (7002, 7003):
        hist = load_history(store, "SN1")
        assert len(hist.cycles) == 2
        raised, pipe = run(Scenario(duration_s=70, seed=seed, apu_type=unit, mismatch=0.0, fault="high_vibration",
                                    magnitude=2.0, onset_s=0, ramp_s=0), cfg, hist)
        assert [f for _, f in raised][:1] == ["high_vibration"], raised
        assert "not added" in remember_cycle(store, "SN1", f"cycle-{seed}", pipe.diagnoser)
    with UnitReferenceStore(store) as st:
        assert len(st.history("SN1").cycles) == 2
        assert st.history("SN2").cycles == []


def _reference(calibrated=True) -> TypeReference:
    rng = np.random.default_rng(3)
    return TypeReference(rng.normal(size=(6, 7)), np.full(7, 0.8), np.full(7, 0.2), np.full(7, 0.3), 2.0,
                         np.zeros((3, 7)), np.ones((3, 7)), 4.0, calibrated, np.eye(3) * 0.1)


def test_unit_offset_is_the_shrunk_mean_of_its_cycles():
    ref = _reference()
    assert UnitHistory().offset(ref)[0].tolist() == [0.0] * 7
    phi = (1.0, 0.5, 0.2, 0.0, 0.1, -0.2)
    d = np.arange(7) / 10.0
    theta = ref.steady(list(phi)) + d
    cycles = [CycleReference(tuple(theta), phi, 1000)] * 4
    delta, var, sc2 = UnitHistory("u", cycles).offset(ref, prior_dof=1.0)
    # identical cycles: no scatter of their own, so s_c^2 = prior 1 dof / (1 + 3) of the type's, floored at 1/4
    assert sc2 == pytest.approx(np.full(7, 0.3 ** 2 / 4))
    su2 = 0.8 ** 2
    gain = 4 * su2 / (4 * su2 + sc2)
    assert delta == pytest.approx(gain * d)
    assert var == pytest.approx(su2 * sc2 / (4 * su2 + sc2))
    assert (var < su2).all()


def test_absolute_likelihood_equals_the_dense_mixture():
    """The Sherman-Morrison form against scipy's multivariate normal on the components it keeps."""
    cc = load_config()["classifier"]
    lik = AbsoluteLikelihood(HYPOTHESES, cc)
    rng = np.random.default_rng(11)
    comps = fault_directions(cc)
    for _ in range(20):
        sigma = rng.uniform(0.1, 2.0, 7)
        lam = 1.0 / sigma ** 2
        lam[4] = 0.0                                     # accel_deficit left out, as the test does
        keep = lam > 0
        dev = rng.normal(scale=2.0, size=7)
        fast = lik.loglik(dev, lam)
        D = np.diag(sigma[keep] ** 2)
        ref = {h: [] for h in HYPOTHESES}
        for h, u, m, s, w in comps:
            s_abs = max(s, m)
            uk = u[keep]
            ref[h].append(np.log(w) + multivariate_normal(m * uk, D + s_abs ** 2 * np.outer(uk, uk)).logpdf(dev[keep]))
        ref["healthy"] = [multivariate_normal(np.zeros(keep.sum()), D).logpdf(dev[keep])]
        ref["unknown"] = [multivariate_normal(np.zeros(keep.sum()), D * cc["unknown_inflation"]).logpdf(dev[keep])]
        dense = np.array([np.logaddexp.reduce(ref[h]) for h in HYPOTHESES])
        assert fast - fast[0] == pytest.approx(dense - dense[0], abs=1e-8)


def test_hung_start_in_the_start_is_the_half_mixture_of_healthy_and_unknown():
    cc = load_config()["classifier"]
    lik = AbsoluteLikelihood(HYPOTHESES, cc)
    lam = np.full(7, 4.0)
    lam[4] = 0.0
    ih, iu = HYPOTHESES.index("hung_start"), HYPOTHESES.index("unknown")
    for dev in (np.zeros(7), np.full(7, 3.0)):
        steady, start = lik.loglik(dev, lam), lik.loglik(dev, lam, starting=True)
        assert steady[ih] == pytest.approx(steady[0])        # its direction is not in the test
        assert start[ih] == pytest.approx(np.logaddexp(start[0], start[iu]) - np.log(2.0))
        assert np.delete(start, ih).tolist() == np.delete(steady, ih).tolist()
    big = lik.loglik(np.full(7, 3.0), lam, starting=True)
    assert big[ih] > big[0]                                  # far off the start curve: more hung than healthy


def test_start_coordinate_is_the_start_s_highest_speed_or_its_time():
    c = StartCoordinate("speed", 50000.0)
    got = [c.step(True, t, n) for t, n in ((0.0, -50.0), (1.0, 10000.0), (2.0, 9000.0), (3.0, 25000.0))]
    assert got == [0.0, 0.2, 0.2, 0.5]                       # never backwards, never below 0
    assert c.step(False, -1.0, 48000.0) == -1.0 and c.step(True, 0.0, 1000.0) == 0.02
    assert StartCoordinate("time", 50000.0).step(True, 7.5, 30000.0) == 7.5


def test_a_start_later_than_healthy_starts_at_its_speed_is_late():
    ref = TypeReference(np.zeros((6, 7)), np.ones(7), np.ones(7), np.ones(7), 0.1, np.zeros((3, 7)),
                        np.ones((3, 7)), 4.0, True, np.eye(3), "speed", np.array([2.0, 5.0, 9.0]),
                        np.array([0.5, 1.0, 1.0]), 3.0)
    assert not ref.late(0.15, 7.9) and ref.late(0.15, 8.1)    # bin 1: 5 s + 3 x 1 s
    assert not ref.late(0.35, 100.0) and not ref.late(-1.0, 100.0)   # no schedule past the last bin
    assert not _reference().late(0.15, 100.0)                 # the time axis has no schedule


def test_fuse_floors_each_fault_at_the_prior_and_normalises():
    p = fuse([0.999, 1e-9, 1e-3] + [0.0] * 5, np.array([0.0, 5.0, 0.0, 0, 0, 0, 0, 0]), 0.01)
    assert sum(p) == pytest.approx(1.0)
    assert p[1] > p[2] == p[3] > 0.0                     # the prior lifted fault 1, the likelihood did the rest
    assert p[1] == pytest.approx(0.01 * np.exp(5.0) / (0.999 + 0.01 * np.exp(5.0) + 0.01 * 6), rel=1e-9)


def test_uncalibrated_reference_keeps_the_cycle_record_and_adds_no_evidence():
    cfg = load_config(None, {"reference": {"calibrated": False}})
    raised, pipe = run(Scenario(duration_s=70, seed=9), cfg)
    ref = pipe.diagnoser.reference
    assert ref.loglik.tolist() == [0.0] * len(HYPOTHESES)
    rec = ref.cycle_record()
    assert rec is not None and rec.samples >= 500


@pytest.mark.parametrize("phase", ONSET_PHASES)
def test_onsets_fall_in_their_phase(phase):
    for seed in range(20):
        sc = resolve(Scenario(duration_s=150, seed=seed))
        prof = sc.profile
        onset, ramp = onset_in_phase(phase, np.random.default_rng(seed), prof, 150.0, RAMP_RANGES["egt_overtemp"])
        if phase == "poweron":
            assert (onset, ramp) == (0.0, 0.0)
        elif phase == "start":
            assert 3.0 <= onset <= 25.0 and ramp <= 10.0
        elif phase == "run":
            assert 40.0 <= onset <= prof.cooldown_at_s and onset < prof.cooldown_at_s
        else:
            assert prof.cooldown_at_s < onset <= prof.shutdown_at_s - 5.0 and ramp <= 2.0


def test_counts_carried_over_from_a_fault_memory_do_not_keep_a_healthy_cycle_out(tmp_path):
    """A fault memory (issue 17) loads the unit's occurrence counts into the latch at start; the history
    asks what was raised in this run, not what was ever counted."""
    cfg = load_config()
    pipe = Pipeline(DB, cfg, CollectingSink(keep_frames=False, topics=set()), ts_source="recorded",
                    listen_only=True, trend=False)
    pipe.diagnoser.alarms.occurrences.update({"egt_overtemp": 3})
    for kind, item in ScenarioRun(Scenario(duration_s=70, seed=9)):
        if kind == "frame":
            pipe.on_frame(item)
    pipe.finish()
    assert pipe.diagnoser.alarms.raised_in_run == set()
    assert "added" in remember_cycle(tmp_path / "t.sqlite", "SN9", "c1", pipe.diagnoser)


def test_a_known_unit_s_start_offset_is_its_starts_shrunk_mean_and_survives_the_store():
    ref = TypeReference(np.zeros((6, 7)), np.full(7, 1.0), np.ones(7), np.full(7, 0.5), 0.1, np.zeros((3, 7)),
                        np.ones((3, 7)), 4.0, True, np.eye(3), "speed")
    nan = float("nan")
    rows = ((0.2,) * 7, (0.4,) * 7, (nan,) * 7)
    rec = CycleReference((0.0,) * 7, (1.0, 0, 0, 0, 0, 0), 600, 0.1, rows)
    back = CycleReference.from_dict(__import__("json").loads(__import__("json").dumps(rec.as_dict())))
    assert back.start_bin == 0.1 and np.isnan(back.start_theta[2][0]) and back.start_theta[1][0] == 0.4
    off = UnitHistory("U", [back, back]).start_offset(ref)
    gain = 2 / (2 + 0.25)                                       # n / (n + (s_c / s_u)^2)
    assert off[0] == pytest.approx([0.2 * gain] * 7) and off[1] == pytest.approx([0.4 * gain] * 7)
    assert off[2].tolist() == [0.0] * 7                         # no start of the unit reached that bin
    other_bins = CycleReference((0.0,) * 7, (1.0, 0, 0, 0, 0, 0), 600, 2.0, rows)
    assert UnitHistory("U", [other_bins]).start_offset(ref).tolist() == np.zeros((3, 7)).tolist()


def test_start_spread_is_widened_where_the_start_curve_is_steep():
    from gateway.calibration.reference_fit import _bin_shift
    mean = np.zeros((4, 7))
    mean[:, 0] = [0.0, 0.0, 4.0, 4.0]
    shift = _bin_shift(mean)
    assert shift[:, 0].tolist() == [0.0, 2.0, 2.0, 0.0] and not shift[:, 1:].any()


def _start_log(i: int, d_tin: float, slope_egt: float, rng) -> "LogSamples":
    """A synthetic healthy start (speed 0 -> 0.6 n_ref over 30 s) whose egt_offset is 2 + slope d_tin plus
    noise, at inlet temperature 288.15 + 10 d_tin K; no steady running."""
    from gateway.calibration.samples import LogSamples
    n = 1500
    t = np.linspace(0.0, 30.0, n)
    c = np.linspace(0.0, 0.6, n)
    phi = np.zeros((n, 6))
    phi[:, 0], phi[:, 4] = 1.0, d_tin
    theta = np.zeros((n, 7))
    theta[:, 0] = 2.0 + slope_egt * d_tin + rng.normal(0.0, 0.05)
    return LogSamples(f"log{i}", t, np.ones(n), c, t, phi, theta, np.zeros(n, bool), np.zeros((n, 7)),
                      np.zeros(n), ())


def test_start_reference_follows_the_inlet_temperature_where_starts_do():
    """fit_start: a start's theta against the logs' ambient per bin; the reference at another inlet
    temperature is the fitted line there, and the spread is what is left about it (not the ambient's)."""
    from gateway.calibration.reference_fit import fit_start
    rng = np.random.default_rng(3)
    d_tins = np.linspace(-3.5, 3.0, 12)                       # 253 K ... 318 K
    logs = [_start_log(i, d, -0.6, rng) for i, d in enumerate(d_tins)]
    fit = fit_start(logs, 0.04, 6.0, axis="speed")
    assert fit["start_ambient"].shape == (len(fit["start_mean"]), 2, 7)
    assert np.allclose(fit["start_ambient"][:, 0, 0], -0.6, atol=0.05)       # the dT slope of egt_offset
    assert not fit["start_ambient"][:, 1, :].any() and not fit["start_ambient"][:, 0, 1:].any()
    assert np.allclose(fit["start_mean"][:, 0], 2.0, atol=0.05)
    ref = TypeReference(np.zeros((6, 7)), np.ones(7), np.ones(7), np.ones(7), 0.04, fit["start_mean"],
                        fit["start_sigma"], 6.0, True, np.zeros((3, 3)), "speed", start_ambient=fit["start_ambient"])
    mean, spread = ref.start(0.3, (-2.0, 0.0))                # a cold day, 268 K
    assert mean[0] == pytest.approx(2.0 + 1.2, abs=0.1)
    assert spread[0] < 0.5                                    # the ambient's 2 units are not in the spread
    flat = fit_start([_start_log(i, d, 0.0, rng) for i, d in enumerate(d_tins)], 0.04, 6.0, axis="speed")
    assert not flat["start_ambient"].any()                    # no slope where none stands out


def test_few_logs_keep_no_start_slope_of_noise(monkeypatch):
    """Six logs whose start EGT scatters bin by bin, independent of the ambient: the start's many bins are
    tested at the t quantile of their few degrees of freedom, so noise is not fitted as an ambient slope
    (a fixed |t| >= 3 keeps some, each narrowing its bin's spread to a fit of noise)."""
    from gateway.calibration import reference_fit as rf
    rng = np.random.default_rng(11)
    logs = []
    for i, d in enumerate(np.linspace(-3.0, 3.0, 6)):
        s = _start_log(i, d, 0.0, rng)
        k = np.floor(s.start_c / 0.04).astype(int)
        s.theta[:, 0] += rng.normal(0.0, 0.3, size=k.max() + 1)[k]
        logs.append(s)
    kept = int(np.count_nonzero(rf.fit_start(logs, 0.04, 6.0, axis="speed")["start_ambient"]))
    monkeypatch.setattr(rf, "start_slope_t", lambda n: 3.0)
    kept_at_3 = int(np.count_nonzero(rf.fit_start(logs, 0.04, 6.0, axis="speed")["start_ambient"]))
    assert kept == 0 and kept_at_3 >= 1
