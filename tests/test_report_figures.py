"""The figure functions on plain data: real PNGs, drawn content, tolerant of missing values."""

from __future__ import annotations

import matplotlib.image as mpimg
import numpy as np
import pytest

from gateway.report import figures


def _image(path) -> np.ndarray:
    with open(path, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    return mpimg.imread(path)


def _colored_fraction(img: np.ndarray) -> float:
    """Share of pixels that are neither white/grey nor black (lines in colour)."""
    rgb = img[..., :3]
    return float(((rgb.max(axis=2) - rgb.min(axis=2)) > 0.25).mean())


def test_roc_of_method_and_baselines(tmp_path):
    fpr = np.linspace(0, 1, 21)
    curves = {"method": (list(fpr), list(np.sqrt(fpr)), 0.667),
              "threshold": (list(fpr), list(fpr ** 0.8), 0.556),
              "cusum": ([0.0, 0.1, 1.0], [0.0, 0.7, 1.0], float("nan"))}
    p = figures.plot_roc(curves, tmp_path / "roc.png")
    img = _image(p)
    assert img.shape[0] > 400 and img.shape[1] > 400
    assert _colored_fraction(img) > 0.002


def test_posteriors_without_onset_and_parameter_without_truth(tmp_path):
    post = [{"t": 100 + 0.1 * k, "posterior": {"healthy": 1 - 0.01 * k, "egt_overtemp": 0.01 * k}} for k in range(50)]
    p = figures.plot_posteriors(post, 0.9, None, tmp_path / "p.png", t0=100.0)
    assert _colored_fraction(_image(p)) > 0.002
    meas = [{"t": 0.1 * k, "egt": None if k % 3 == 0 else 900.0 + k} for k in range(60)]
    est = [{"t": 0.1 * k, "state": {"egt": 900.0 + k}, "std": {"egt": 2.0}} for k in range(60)]
    p = figures.plot_parameter("egt", meas, est, None, tmp_path / "egt.png")
    assert _colored_fraction(_image(p)) > 0.002


def test_nis_bound_per_dof_and_empty_input(tmp_path):
    from scipy.stats import chi2

    b = figures.chi2_bound(np.array([5, 4, 0, 1]), 0.01)
    assert b[0] == pytest.approx(chi2.ppf(0.99, 5)) and b[1] == pytest.approx(chi2.ppf(0.99, 4))
    assert np.isnan(b[2]) and b[3] == pytest.approx(6.634896601)
    t, nis, dof = figures.nis_series([{"t": 0, "nis": None, "dof": 0}, {"t": 1, "nis": 3.0, "dof": 5}])
    assert list(t) == [1] and list(nis) == [3.0]
    p = figures.plot_nis([], tmp_path / "nis.png")
    _image(p)


def test_start_window_from_the_mode_signal():
    meas = [{"t": 0.1 * k, "mode": 1 if k < 100 else 2 if k < 200 else 3} for k in range(400)]
    assert figures.start_window(meas, 0.0) == pytest.approx(20.0 + 10.0)
    assert figures.start_window([{"t": 5.0, "mode": 3}], 5.0) == pytest.approx(65.0)  # no start in the log
