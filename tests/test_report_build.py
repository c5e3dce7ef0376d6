"""apugw report: figures and summary.md from a real MCAP log written with McapLog and the topic schemas."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest

from gateway.cli import main
from gateway.contract import HYPOTHESES, MEASURED_NAMES
from gateway.errors import UsageError
from gateway.recording import McapLog, schemas
from gateway.report import build_report

DT = 0.05
N = 800                      # 40 s
ONSET = 20.0
RAISED_T = 21.5
CLEARED_T = 35.0
STATE = list(MEASURED_NAMES) + ["egt_bias"]
NOISE = {"rotor_speed": 800.0, "egt": 12.0, "oil_pressure": 18.0, "fuel_flow": 2.0, "vibration": 0.3}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _truth_value(name: str, t: float) -> float:
    if name == "rotor_speed":
        return 10100.0 if t < 5 else 15150.0 if t < 13 else 50500.0 * min(1.0, 0.6 + 0.02 * (t - 13))
    base = {"egt": 900.0, "oil_pressure": 300.0, "fuel_flow": 60.0, "vibration": 3.0}[name]
    return base + 0.5 * t


def _posterior(t: float) -> dict:
    # egt_overtemp rises linearly from 0.01 at onset to 0.99 ten seconds later
    pf = 0.01 if t < ONSET else min(0.99, 0.01 + 0.098 * (t - ONSET))
    rest = (1.0 - pf) / 7.0
    p = {h: rest * 0.1 for h in HYPOTHESES}
    p["healthy"] = 1.0 - pf - 6 * rest * 0.1
    p["egt_overtemp"] = pf
    return p


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    """A 40 s simulated run: measurements with noise, estimates, truth, an egt_overtemp onset at 20 s."""
    path = tmp_path_factory.mktemp("report") / "run.mcap"
    rng = np.random.default_rng(5)
    meas, est, truth, posts = [], [], [], []
    with McapLog(path, metadata={"command": "test"}) as log:
        for topic, sch in schemas.standard(STATE, sim=True).items():
            log.add_channel(topic, sch)
        log.json("/sim/labels", 0.0, {"t": 0.0, "fault": "egt_overtemp", "onset_s": ONSET, "ramp_s": 5.0,
                                      "magnitude": 25.0, "sensor": None, "kind": None, "seed": 3,
                                      "mismatch": 0.02, "noise_scale": 1.0, "duration_s": 40.0})
        health_written = False
        for k in range(N):
            t = round(k * DT, 6)
            tr = {n: _truth_value(n, t) for n in MEASURED_NAMES}
            tr_rec = dict(tr, t=t, fault_level=0.0 if t < ONSET else 1.0)
            log.json("/sim/truth", t, tr_rec)
            truth.append(tr_rec)
            m = {"t": t, "mode": 1.0 if t < 10 else 2.0 if t < 15 else 3.0, "speed_setpoint": 50500.0,
                 "fuel_command": 50.0, "generator_load": 0.0, "bleed_demand": 0.0, "starter_on": 1.0,
                 "inlet_temp": 288.0, "ambient_pressure": 101.3, "oil_temp": 80.0}
            for n in MEASURED_NAMES:
                m[n] = tr[n] + NOISE[n] * rng.standard_normal()
            if k % 50 == 7:
                m["egt"] = None        # invalid samples must be left out, not counted as 0
            log.json("/apu/measurement", t, m)
            meas.append(m)
            e = {"t": t, "state": {n: tr[n] + 0.3 * NOISE[n] * rng.standard_normal() for n in MEASURED_NAMES},
                 "std": {n: 0.3 * NOISE[n] for n in MEASURED_NAMES}}
            e["state"]["egt_bias"] = 0.0
            e["std"]["egt_bias"] = 1.0
            log.json("/apu/estimate", t, e)
            est.append(e)
            dof = 5 if k % 10 else 4
            log.json("/apu/innovation", t, {
                "t": t, "innovation": {n: 0.0 for n in MEASURED_NAMES},
                "normalized": {n: 0.0 for n in MEASURED_NAMES},
                "nis": 100.0 if k % 100 == 3 else 4.0, "dof": dof, "gated": []})
            p = _posterior(t)
            mp = max(p, key=p.get)
            log.json("/apu/posterior", t, {"t": t, "posterior": p, "map": mp, "map_probability": p[mp]})
            posts.append({"t": t, "posterior": p})
            if t >= RAISED_T and not health_written:
                health_written = True
                log.json("/apu/health", t, {"t": t, "health_state": "CAUTION", "decision": "egt_overtemp",
                                            "alarms": ["egt_overtemp"],
                                            "event": {"kind": "raised", "fault": "egt_overtemp", "spn": 520193,
                                                      "fmi": 0, "occurrence_count": 1}})
            if abs(t - CLEARED_T) < 1e-9:
                log.json("/apu/health", t, {"t": t, "health_state": "NORMAL", "decision": "healthy",
                                            "alarms": [],
                                            "event": {"kind": "cleared", "fault": "egt_overtemp", "spn": 520193,
                                                      "fmi": 0, "occurrence_count": 1}})
            if k % 20 == 0:
                log.json("/gateway/stats", t, {"t": t, "frames_rx": 1000 * k + 17, "frames_tx": 31 * k,
                                               "rates_fps": {"APU_EngineData1": 100.0},
                                               "errors": {"crc": 2, "counter_lost": 3}, "unknown_ids": 4,
                                               "clashes": 0, "dropped": 0, "log_errors": 0})
    return {"path": path, "meas": meas, "est": est, "truth": truth, "posts": posts}


def _rmse(recs_a, key_a, truth, name, valid):
    """RMSE over the vectors where the raw measurement was valid (Table 1 compares like with like)."""
    err = []
    for a, tr, m in zip(recs_a, truth, valid):
        v = key_a(a)
        if v is not None and m[name] is not None:
            err.append(v - tr[name])
    return math.sqrt(sum(e * e for e in err) / len(err)), len(err)


def _is_png(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path} is not a PNG"
    w, h = struct.unpack(">II", data[16:24])  # IHDR width/height
    return w, h


@pytest.fixture(scope="module")
def report(sim_log, tmp_path_factory):
    return build_report(sim_log["path"], tmp_path_factory.mktemp("out"), beta=0.95)


def test_figures_are_real_pngs(report):
    r = report
    names = set(r["figures"])
    assert set(MEASURED_NAMES) <= names and {"posteriors", "nis", "start"} <= names
    for name, p in r["figures"].items():
        p = Path(p)
        assert p.parent == Path(r["summary"]).parent
        w, h = _is_png(p)
        assert w >= 500 and h >= 300
        assert p.stat().st_size > 10_000, f"{name}: {p.stat().st_size} bytes: too small to hold a plot"


def test_summary_holds_the_computed_numbers(sim_log, report):
    r = report
    text = Path(r["summary"]).read_text()
    # duration and the last /gateway/stats
    assert f"{(N - 1) * DT:.2f} s ({N} measurement vectors)" in text
    last_k = (N - 1) // 20 * 20
    assert f"{1000 * last_k + 17} received, {31 * last_k} sent; errors 5 (counter_lost 3, crc 2)" in text
    assert "unknown ids 4" in text
    # fault timeline with SPN/FMI and the detection delay
    raised_t = round(math.ceil(RAISED_T / DT - 1e-9) * DT, 6)
    assert f"| {raised_t:.2f} | raised | egt_overtemp | 520193 | 0 | 1 | CAUTION |" in text
    assert f"| {CLEARED_T:.2f} | cleared | egt_overtemp | 520193 | 0 | 1 | NORMAL |" in text
    assert f"alarm delay: {raised_t - ONSET:.2f} s" in text
    p_hit = next(p["t"] for p in sim_log["posts"] if p["t"] >= ONSET and p["posterior"]["egt_overtemp"] >= 0.95)
    assert r["detection"]["posterior_delay_s"] == pytest.approx(p_hit - ONSET)
    assert f"posterior delay (P(egt_overtemp) >= beta = 0.95): {p_hit - ONSET:.2f} s" in text
    assert "false alarms before onset: 0" in text
    # RMSE against the truth, computed independently here
    for name in ("rotor_speed", "egt", "oil_pressure"):
        raw, n = _rmse(sim_log["meas"], lambda m: m[name], sim_log["truth"], name, sim_log["meas"])
        ekf, _ = _rmse(sim_log["est"], lambda e: e["state"][name], sim_log["truth"], name, sim_log["meas"])
        red = 100 * (1 - ekf / raw)
        assert r["rmse"][name]["raw"] == pytest.approx(raw, rel=1e-9)
        assert f"| {name} (" in text and f"| {raw:.3f} | {ekf:.3f} | {red:.1f} | {n} |" in text
    assert r["rmse"]["egt"]["n"] == N - N // 50  # the invalid EGT samples are left out
    # NIS: 8 steps of 800 are 100 (above chi2_0.99 for 4 or 5 dof), the rest 4.0 (below)
    assert r["nis"]["above_fraction"] == pytest.approx(8 / N)
    assert "1.00 % of them" in text


def test_healthy_log_counts_false_alarms(tmp_path):
    path = tmp_path / "healthy.mcap"
    with McapLog(path) as log:
        for topic, sch in schemas.standard(STATE, sim=True).items():
            log.add_channel(topic, sch)
        log.json("/sim/labels", 0.0, {"t": 0.0, "fault": "healthy", "onset_s": None, "seed": 9})
        for k in range(40):
            t = k * 0.1
            log.json("/apu/measurement", t, {"t": t, **{n: 1.0 for n in MEASURED_NAMES}})
            log.json("/apu/estimate", t, {"t": t, "state": {n: 1.0 for n in STATE}, "std": {n: 0.1 for n in STATE}})
            p = {h: (0.93 if h == "healthy" else 0.01) for h in HYPOTHESES}
            log.json("/apu/posterior", t, {"t": t, "posterior": p, "map": "healthy", "map_probability": 0.93})
        log.json("/apu/health", 2.0, {"t": 2.0, "health_state": "WARNING", "decision": "oil_pressure_drop",
                                      "alarms": ["oil_pressure_drop"], "event": {
                                          "kind": "raised", "fault": "oil_pressure_drop", "spn": 520195, "fmi": 1,
                                          "occurrence_count": 1}})
    r = build_report(path, tmp_path / "out")
    text = Path(r["summary"]).read_text()
    assert r["detection"]["false_alarms"] == 1
    assert "Faults raised: 1 (false alarms: oil_pressure_drop)" in text
    assert "No /sim/truth in the log" in text and r["rmse"] is None
    assert "start" not in r["figures"] and "nis" not in r["figures"]


def test_cli_report_prints_the_paths(sim_log, tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["report", str(sim_log["path"]), "--out", str(out), "--beta", "0.9"]) == 0
    printed = capsys.readouterr().out.split()
    assert str(out / "summary.md") in printed and str(out / "posteriors.png") in printed
    assert all(Path(p).is_file() for p in printed)


def test_not_an_mcap_file_exits_2(tmp_path, capsys):
    bad = tmp_path / "notes.mcap"
    bad.write_text("(1.0) vcan0 140#00\n")
    assert main(["report", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "not an MCAP file" in err
    assert not (tmp_path / "o").exists()


def test_missing_file_and_missing_topics(tmp_path, capsys):
    assert main(["report", str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "o")]) == 2
    assert "nope.mcap" in capsys.readouterr().err
    raw = tmp_path / "raw.mcap"
    with McapLog(raw) as log:  # a raw-frame recording: no gateway topics
        log.add_channel("/apu/measurement", schemas.measurement())
        log.json("/apu/measurement", 0.0, {"t": 0.0})
    with pytest.raises(UsageError) as exc:
        build_report(raw, tmp_path / "o")
    assert str(raw) in str(exc.value) and "/apu/estimate, /apu/posterior" in str(exc.value)
    assert "/apu/measurement" not in str(exc.value).split("no messages on")[1].split(";")[0]


def test_bad_beta_is_usage_error(sim_log, tmp_path):
    assert main(["report", str(sim_log["path"]), "--out", str(tmp_path / "o"), "--beta", "1.5"]) == 2
