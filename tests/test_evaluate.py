"""`apugw evaluate` on a small protocol, on two seeds, under mismatch, frame loss and jitter.

The same configuration must hold on both seeds (nothing is chosen per seed); the JSON has the
fields the issue names; frames.decoded shows the CAN path was taken.
"""

import json
import math

import pytest

from gateway.cli import main

SEEDS = (11, 12)
CYCLES, FAULTY, DURATION, DROP = 8, 4, 120.0, 0.02


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = {}
    for seed in SEEDS:
        d = tmp_path_factory.mktemp(f"eval{seed}")
        rc = main(["evaluate", "--cycles", str(CYCLES), "--faulty", str(FAULTY), "--seed", str(seed),
                   "--duration", str(DURATION), "--mismatch", "0.03", "--drop-rate", str(DROP), "--jitter-ms", "3",
                   "--units", "4", "--history", "1",
                   "--jobs", "2", "--out", str(d), "--json", str(d / "copy.json")])
        assert rc == 0
        out[seed] = (d, json.loads((d / "results.json").read_text()))
    return out


def test_json_has_every_named_field_and_the_files_exist(runs):
    for seed, (d, r) in runs.items():
        for k in ("accuracy", "sensitivity", "specificity", "ppv", "npv", "auc", "isolation_accuracy",
                  "false_alarms_per_hour", "wall_s"):
            assert k in r, k
        assert set(r["confusion"]) == {"tp", "fp", "fn", "tn"}
        assert sum(r["confusion"].values()) == CYCLES
        for p in ("rotor_speed", "egt", "oil_pressure"):
            assert set(r["rmse"][p]) >= {"raw", "ekf", "reduction_pct"}
        assert set(r["detection_delay_s"]) >= {"median", "p95"} and set(r["code_delay_s"]) >= {"median", "p95"}
        assert set(r["baselines"]) == {"threshold", "literal_bayes", "cusum", "nis_chi2"}
        for b in r["baselines"].values():
            assert sum(b["confusion"].values()) == CYCLES
        assert r["protocol"]["seed"] == seed and r["protocol"]["drop_rate"] == DROP
        assert (d / "report.md").read_text().startswith("# apu-gateway evaluation")
        for f in ("figure1_rotor_speed_start.png", "figure2_posterior.png", "figure3_roc.png"):
            assert (d / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert json.loads((d / "copy.json").read_text())["accuracy"] == r["accuracy"]
        # faults in every onset phase, each phase's figures, and the units' healthy history
        phases = r["by_onset_phase"]
        assert sum(v["cycles"] for v in phases.values()) == FAULTY
        for v in phases.values():
            assert set(v) == {"cycles", "sensitivity", "isolation_accuracy", "detection_delay_s_median",
                              "code_delay_s_median"}
        assert {c["phase"] for c in r["cycles"] if c["fault"] != "healthy"} <= {"poweron", "start", "run", "cooldown"}
        assert r["history"]["cycles"] == 4 and r["history"]["kept"] + r["history"]["false_alarm_cycles"] == 4
        assert "Detection by onset phase" in (d / "report.md").read_text()


def test_the_can_path_was_taken(runs):
    for _seed, (_d, r) in runs.items():
        fr = r["frames"]
        # ~180 ECU frames/s per cycle, less the dropped ones; every one was decoded or counted as an error
        expected = CYCLES * DURATION * 180 * (1 - DROP)
        assert fr["sent"] == pytest.approx(expected, rel=0.05)
        assert fr["decoded"] + fr["errors"] >= fr["sent"] * 0.99
        assert fr["decoded"] >= fr["sent"] * 0.98


def test_same_configuration_holds_on_both_seeds(runs):
    (_d1, a), (_d2, b) = runs[SEEDS[0]], runs[SEEDS[1]]
    assert a["config"] == b["config"]
    for r in (a, b):
        assert r["accuracy"] >= 0.75, r["confusion"]
        assert r["auc"] >= 0.8
        for p in ("rotor_speed", "egt", "oil_pressure"):
            assert r["rmse"][p]["reduction_pct"] >= 50.0, (p, r["rmse"][p])
    assert abs(a["accuracy"] - b["accuracy"]) <= 0.25


def test_bad_protocol_is_exit_2(tmp_path, capsys):
    assert main(["evaluate", "--cycles", "4", "--faulty", "9", "--out", str(tmp_path)]) == 2
    assert "--faulty 9" in capsys.readouterr().err
    assert main(["evaluate", "--beta", "1.5", "--out", str(tmp_path)]) == 2
    assert "--beta" in capsys.readouterr().err


@pytest.mark.parametrize("every_n", [1, 3])
def test_table1_from_vectors_and_steps_equals_rmse_table_on_the_logged_records(every_n):
    """The evaluation's Table 1 series are collected from the measurement vectors and diagnosis
    steps instead of the /apu/measurement and /apu/estimate records; the numbers must be the same
    bit for bit (frame loss and jitter make invalid channels and uneven times)."""
    from gateway.config import load_config
    from gateway.contract import load_database
    from gateway.evaluation.rmse import Table1Series, rmse_table
    from gateway.pipeline import CollectingSink, Pipeline
    from sim.scenario import Scenario, ScenarioRun

    cfg = load_config(None, overrides={"log": {"estimator_every_n": every_n}})
    sink = CollectingSink(keep_frames=False, topics={"/apu/measurement", "/apu/estimate"})
    pipe = Pipeline(load_database(), cfg, sink, ts_source="recorded")
    series = Table1Series(names=("rotor_speed", "egt", "oil_pressure", "fuel_flow", "vibration"),
                          estimator_every_n=pipe.estimator_every_n)
    pipe.observers.append(series.add_step)
    truth = []
    for kind, item in ScenarioRun(Scenario(duration_s=60.0, seed=9, drop_rate=0.05, jitter_ms=3.0)):
        if kind == "frame":
            pipe.on_frame(item)
        else:
            truth.append(item)
            series.add_truth(item)
    pipe.finish()
    meas, est = sink.records["/apu/measurement"], sink.records["/apu/estimate"]
    assert any(r["oil_pressure"] is None for r in meas)          # invalid channels were skipped
    for t_from in (None, 30.0):
        want = rmse_table(meas, est, truth, names=series.names, t_from=t_from)
        got = series.table(t_from)
        assert repr(got) == repr(want)
        assert all(v["n"] > 300 and v["ekf"] < v["raw"] for v in got.values())
    assert len(est) < len(meas) / (every_n - 0.5)                 # estimates logged every n-th step


def test_table1_series_takes_truth_records_with_values_missing_as_rmse_table_does():
    """A truth record may lack a parameter or carry None for it: that parameter's truth series
    leaves the record out, the others keep it (the same numbers as rmse_table on the records)."""
    from gateway.config import load_config
    from gateway.contract import load_database
    from gateway.evaluation.rmse import Table1Series, rmse_table
    from gateway.pipeline import CollectingSink, Pipeline
    from sim.scenario import Scenario, ScenarioRun

    sink = CollectingSink(keep_frames=False, topics={"/apu/measurement", "/apu/estimate"})
    pipe = Pipeline(load_database(), load_config(), sink, ts_source="recorded")
    series = Table1Series(estimator_every_n=pipe.estimator_every_n)
    pipe.observers.append(series.add_step)
    truth = []
    for kind, item in ScenarioRun(Scenario(duration_s=30.0, seed=5)):
        if kind == "frame":
            pipe.on_frame(item)
            continue
        k = len(truth)
        item = dict(item)
        if k % 7 == 0:
            del item["egt"]
        if k % 11 == 0:
            item["oil_pressure"] = None
        if 1000 <= k < 3000:
            item["rotor_speed"] = float("nan")                 # present: kept, and the RMSE is NaN
        truth.append(item)
        series.add_truth(item)
    pipe.finish()
    assert any("egt" not in r for r in truth) and any(r["oil_pressure"] is None for r in truth)
    meas, est = sink.records["/apu/measurement"], sink.records["/apu/estimate"]
    got, want = series.table(), rmse_table(meas, est, truth, names=series.names)
    assert repr(got) == repr(want)
    assert math.isfinite(got["egt"]["raw"]) and math.isfinite(got["oil_pressure"]["ekf"])


def test_the_fault_named_is_the_first_code_raised_after_onset():
    """Isolation reads the gateway's fault code (its DM1 entry), as a maintenance shop does; the score's
    crossing names the fault only when no code was raised. A code before the onset is not the fault's."""
    from gateway.evaluation.metrics import delays
    from sim.experiment import ScoreTracker
    tr = ScoreTracker(0.95, onset_s=10.0)
    tr.code(5.0, "egt_overtemp")                    # before the onset: a false alarm, not this fault
    tr.update(11.0, 0.97, "sensor_fault")           # the crossing, MAP sensor_fault
    tr.code(11.4, "high_vibration")
    tr.code(13.0, "sensor_fault")                   # later codes do not rename it
    o = tr.outcome("high_vibration", 0.04)
    assert (o.detected_t, o.isolated, o.coded_t) == (11.0, "high_vibration", 11.4)
    assert delays([o], "coded_t")["median"] == pytest.approx(1.4)
    bare = ScoreTracker(0.95, onset_s=10.0)
    bare.update(12.0, 0.99, "oil_pressure_drop")
    o2 = bare.outcome("oil_pressure_drop", 0.04)
    assert (o2.isolated, o2.coded_t) == ("oil_pressure_drop", None)
