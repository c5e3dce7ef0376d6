"""The golden test: short runs through the pipeline against their checked-in fingerprints.

Two simulated cycles (healthy; an oil pressure drop from 30 s) and one recorded candump log with
damage a real bus and file carry (tests/data/golden_recorded.log). What is compared, and to which
tolerance: tests/golden/fingerprint.py. A deliberate change to the diagnosis regenerates the
fingerprints with `python -m tests.golden --update` in the same commit, with the reason in its message.
"""

from __future__ import annotations

import copy
import hashlib
import json

import pytest

from golden import CASES, differences, path_of, report, run_case
from golden.fingerprint import RECORDED_LOG


@pytest.mark.parametrize("name", list(CASES))
def test_run_matches_its_checked_in_fingerprint(name):
    want = json.loads(path_of(name).read_text())
    got = json.loads(json.dumps(run_case(name)))
    lines = differences(want, got, want["tolerance"])
    assert not lines, report(name, lines)


def test_the_recorded_log_is_the_one_the_fingerprint_was_made_from():
    want = json.loads(path_of("recorded_log").read_text())
    assert hashlib.sha256(RECORDED_LOG.read_bytes()).hexdigest() == want["input"]["sha256"]


def test_the_fingerprints_hold_decisions_codes_and_samples():
    """A fingerprint that holds nothing would pass anything: each holds the decisions, codes, frame
    counts and samples of its run (the faulty runs raise their fault's code)."""
    for name, fault in (("oil_pressure_drop_cycle", "oil_pressure_drop"), ("recorded_log", "high_vibration")):
        fp = json.loads(path_of(name).read_text())
        assert [c[2] for c in fp["codes"] if c[1] == "raised"][:1] == [fault]
        assert len(fp["samples"]) >= 3 and all(len(s["posterior"]) == 8 and s["state"] for s in fp["samples"])
        assert fp["frames"]["stats"]["frames_rx"] == sum(fp["frames"]["rx"].values())
    log = json.loads(path_of("recorded_log").read_text())
    assert {"crc", "dlc", "unknown_id", "counter_repeat", "timestamp_jump", "remote_frame", "error_frame"} \
        <= set(log["frames"]["stats"]["errors"])
    assert len(log["frames"]["file_problems"]) == 2 and log["frames"]["stats"]["clashes"] == 1


def test_a_difference_beyond_the_tolerance_is_named_by_its_path():
    want = json.loads(path_of("oil_pressure_drop_cycle").read_text())
    tol = want["tolerance"]
    got = copy.deepcopy(want)
    p = got["samples"][1]["posterior"]
    p["healthy"] *= 1 + tol["rel"] / 2                              # within the tolerance
    assert differences(want, got, tol) == []
    p["healthy"] *= 1 + 10 * tol["rel"]                             # beyond it
    got["health"].insert(2, [41.9, "CAUTION", "oil_pressure_drop", []])
    lines = differences(want, got, tol)
    assert any(ln.startswith(".samples[1].posterior.healthy: checked in") for ln in lines)
    assert any(ln.startswith(".health: 4 items checked in, 5 in this run") for ln in lines)
    assert any('+[41.9, "CAUTION", "oil_pressure_drop", []]' in ln for ln in lines)
