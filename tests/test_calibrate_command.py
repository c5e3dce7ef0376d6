"""`apugw calibrate`: a type file from healthy logs, refusals with exit 2, warnings, a loadable --config."""

import tomllib
from pathlib import Path

import pytest

from gateway.cli import main
from gateway.config import load_config
from sim.commands.sim import _record_mcap
from sim.scenario import Scenario, ScenarioRun


def write_log(path: Path, **kw) -> str:
    assert _record_mcap(ScenarioRun(Scenario(**kw)), path, None) is not None
    return str(path)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("cal")
    return [write_log(d / f"h{s}.mcap", duration_s=90, seed=s) for s in (901, 902, 903, 904)]


@pytest.mark.slow
def test_calibrate_writes_a_type_file_that_loads_as_a_config(logs, tmp_path, capsys):
    out = tmp_path / "type.toml"
    assert main(["calibrate", *logs, "-o", str(out), "--hold-out", "0"]) == 0
    err = capsys.readouterr().err
    assert "no held-out check" in err                    # said, not silent
    assert "unit-to-unit spread" in err                  # the fit quality per component is printed
    t = tomllib.loads(out.read_text())
    assert set(t) == {"model", "ekf", "classifier", "reference", "trend"}
    assert "trend.limits" in err                           # limits are the type's: asked for, not defaulted
    assert t["reference"]["calibrated"] is True
    assert 49000 < t["model"]["n_ref"] < 52000           # the rated speed is fitted (the bench type: 50,500)
    cfg = load_config(out)
    assert cfg["reference"]["sigma_unit"] == t["reference"]["sigma_unit"]
    assert len(cfg["reference"]["start_mean"]) >= 5
    # the type file is a --config for replay; without the type's limits its forecast is off, and said
    assert main(["replay", logs[0], "--config", str(out)]) == 0
    assert "trend.limits" in capsys.readouterr().err
    out.write_text(out.read_text() + "\n[trend.limits]\negt_running_limit_k = 948.15\negt_start_limit_k = 1173.15\n"
                   "start_time_limit_s = 60.0\noil_pressure_min_kpa = 250.0\nvibration_max_mm_s = 5.0\n")
    assert main(["replay", logs[0], "--config", str(out)]) == 0


def test_calibrate_refuses_too_few_logs(logs, capsys):
    assert main(["calibrate", *logs[:2]]) == 2
    assert "at least 3" in capsys.readouterr().err


def test_calibrate_refuses_a_log_without_steady_running(logs, tmp_path, capsys):
    short = write_log(tmp_path / "short.mcap", duration_s=20, seed=905)
    assert main(["calibrate", *logs[:3], short]) == 2
    err = capsys.readouterr().err
    assert "short.mcap" in err and "steady running" in err


def test_calibrate_refuses_a_missing_file_and_a_bad_hold_out(logs, tmp_path, capsys):
    assert main(["calibrate", *logs[:3], str(tmp_path / "nope.mcap")]) == 2
    assert "nope.mcap: no such file" in capsys.readouterr().err
    assert main(["calibrate", *logs[:3], "--hold-out", "-1"]) == 2


def test_a_log_far_outside_the_others_is_refused_and_a_close_one_is_not():
    import numpy as np

    from gateway.calibration.reference_fit import unit_offset_outliers
    rng = np.random.default_rng(1)
    d = rng.normal(scale=0.2, size=(8, 7))
    assert unit_offset_outliers(d) == []
    d[3, 1] = 3.0                                  # an oil offset of 3 scales (a drop the size of 84 kPa)
    assert [(i, j) for i, j, _ in unit_offset_outliers(d)] == [(3, 1)]
    tiny = rng.normal(scale=0.001, size=(8, 7))
    tiny[2, 5] = 0.05                              # many spreads out, but far below one scale: healthy
    assert unit_offset_outliers(tiny) == []


def test_python_m_gateway_estimation_calibrate_is_an_alias(logs):
    """The older entry point runs `apugw calibrate` (the whole type file), refusals included."""
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-m", "gateway.estimation.calibrate", *logs[:2]], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2
    assert "apugw calibrate" in r.stderr and "at least 3" in r.stderr
