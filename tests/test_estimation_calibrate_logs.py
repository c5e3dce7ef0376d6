"""The model-only fit (gateway.estimation.calibrate.model_only_main) on recorded healthy logs from the bench ECU (a black box):
candump .log files written by python-can, read back through the gateway's own decode/assembly path."""

import can
import numpy as np
import pytest

from gateway.config import load_config
from gateway.diagnosis import Diagnoser
from gateway.errors import UsageError
from gateway.estimation.calibrate import calibrate_logs, vectors_from_log
from gateway.estimation.calibrate import model_only_main as main
from gateway.estimation.model import ApuModel, ModelParams
from sim.scenario import random_scenario, run_scenario


@pytest.fixture(scope="module")
def healthy_logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("healthy")
    paths = []
    for seed in (400001, 400002, 400003):
        res = run_scenario(random_scenario(seed, duration_s=90.0))
        p = d / f"cycle{seed}.log"
        with can.Logger(str(p)) as log:
            for msg in res.frames:
                log.on_message_received(msg)
        paths.append(p)
    return paths


def test_vectors_from_a_log_follow_the_assembly(healthy_logs):
    runs = vectors_from_log(healthy_logs[0])
    assert len(runs) == 1
    t = np.array([m.t for m in runs[0]])
    assert len(t) > 3000 and np.all(np.diff(t) > 0)
    assert np.median(np.diff(t)) == pytest.approx(0.02, rel=0.05)


def test_calibration_from_logs_reproduces_the_shipped_model(healthy_logs, tmp_path):
    out = tmp_path / "model.toml"
    assert main([str(p) for p in healthy_logs] + ["-o", str(out)]) == 0
    cfg = load_config(out)                                  # the output is a valid config file
    fitted, shipped = ApuModel(ModelParams.from_config(cfg["model"])), ApuModel(ModelParams.from_config(load_config()["model"]))
    for u in ([3.0, 50500, 45, 0, 0, 0, 288.15, 101.325], [4.0, 50500, 60, 60, 20, 0, 300.0, 98.0]):
        u = np.array(u)
        # EGT, oil pressure, fuel flow, vibration at two operating points: within two sensor sigmas (3 units
        # of a 3 % unit-to-unit spread against the shipped fit on 8 others: EGT differs most, ~1 sigma)
        diff = np.abs(fitted.steady_state(u)[1:5] - shipped.steady_state(u)[1:5])
        assert np.all(diff < 2.0 * np.array([12.4, 18.7, 1.5, 0.25])), diff
    assert len(cfg["model"]["start_curve"]) > 20
    Diagnoser(cfg)                                          # and the gateway runs on it


def test_noise_sigmas_and_errors(healthy_logs, tmp_path):
    _, sigma, _ = calibrate_logs(healthy_logs[:1])
    assert np.all(sigma > 0) and sigma[1] == pytest.approx(12.4, rel=0.5)
    empty = tmp_path / "other.log"
    with can.Logger(str(empty)) as log:
        for i in range(50):
            log.on_message_received(can.Message(timestamp=i * 0.01, arbitration_id=0x7FF, data=b"\x00" * 8,
                                                is_extended_id=False))
    with pytest.raises(UsageError, match="other.log"):
        calibrate_logs([empty])
    assert main([str(empty)]) == 2
