"""Bad configuration: exit 2 with a message naming the key, before anything touches the bus or the log.

The keys and ranges are the ones in gateway/data/diagnosis.toml and gateway.toml (`key_range` lines).
"Before the bus" is checked, not assumed: `open_bus` of the run command is replaced by a recorder
that fails the test if it is called, and the --log path must not exist afterwards.
"""

from __future__ import annotations

from pathlib import Path

import pytest

import gateway.commands.run as run_cmd
from gateway.cli import main
from gateway.config import defaults

CASES = [
    # (toml text, text that must be in the message)
    ("[ekf]\nr_sigma = [-820.0, 12.4, 18.7, 1.5, 0.25]\n", "ekf.r_sigma"),                # negative noise sigma
    ("[ekf]\nq_physical = [150.0, -1.5, 2.0, 0.3, 0.03]\n", "ekf.q_physical"),           # negative process noise
    ("[ekf]\np0_health = [20.0, 20.0, 0.05, 0.5, 0.05, -500.0]\n", "ekf.p0_health"),
    ("[ekf]\nr_sigma = [0.0, 12.4, 18.7, 1.5, 0.25]\n", "ekf.r_sigma"),                  # singular covariance
    ("[classifier]\nhealthy_sigma = [0.15, 0.15, -0.15, 0.15, 0.15, 0.15]\n", "classifier.healthy_sigma"),
    ("[classifier]\nfault_spread = 0.0\n", "classifier.fault_spread"),
    ("[classifier]\nbeta = 1.5\n", "classifier.beta"),
    ("[classifier]\nbeta = -0.01\n", "classifier.beta"),
    ("[classifier]\nbeta = \"high\"\n", "classifier.beta"),
    ("[classifier]\nprior_healthy = 1.01\n", "classifier.prior_healthy"),
    ("[alarms]\nclear_probability = 2\n", "alarms.clear_probability"),
    ("[comm]\nsilence_timeout_s = -0.5\n", "comm.silence_timeout_s"),
    ("[classifier]\nbeta_typo = 0.9\n", "unknown key 'classifier.beta_typo'"),
    ("[no_such_table]\nx = 1\n", "unknown key 'no_such_table'"),
    ("beta = 0.9\n", "unknown key 'beta'"),                                              # top level, not in its table
    ("[classifier]\nbeta_range = [0.0, 2.0]\n", "classifier.beta_range"),                 # ranges are not overridable
    ("[ekf.r_sigma]\nx = 1\n", "ekf.r_sigma"),                                           # a table where a list is
    ("[classifier\nbeta = 0.9\n", "not valid TOML"),
]


@pytest.fixture
def no_bus(monkeypatch):
    calls = []

    def refuse(**kw):
        calls.append(kw)
        raise AssertionError(f"the bus was opened ({kw}) although the configuration is bad")
    monkeypatch.setattr(run_cmd, "open_bus", refuse)
    return calls


@pytest.mark.parametrize("text,named", CASES)
def test_bad_config_is_exit_2_naming_the_key_before_the_bus(tmp_path, capsys, no_bus, text, named):
    cfg = tmp_path / "user.toml"
    cfg.write_text(text)
    log = tmp_path / "run.mcap"
    rc = main(["run", "-i", "virtual", "-c", "never", "--config", str(cfg), "--log", str(log), "--duration", "0.1"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert named in err, err
    assert str(cfg) in err, "the message must name the file"
    assert no_bus == []
    assert not log.exists(), "a log was started before the configuration was checked"


@pytest.mark.parametrize("text,named", CASES[:3] + CASES[6:7] + CASES[12:13])
def test_bad_config_in_replay_is_exit_2_before_reading_the_file(tmp_path, capsys, text, named):
    cfg = tmp_path / "user.toml"
    cfg.write_text(text)
    out = tmp_path / "out.mcap"
    rc = main(["replay", str(tmp_path / "does-not-matter.log"), "--config", str(cfg), "--log", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and named in err, err
    assert not out.exists()


def test_missing_config_file_is_exit_2(tmp_path, capsys, no_bus):
    rc = main(["run", "-i", "virtual", "-c", "never", "--config", str(tmp_path / "nope.toml"), "--no-log"])
    assert rc == 2 and "nope.toml: config file not found" in capsys.readouterr().err
    assert no_bus == []


def test_every_default_key_with_a_range_is_checked(tmp_path, capsys, no_bus):
    """For each `key_range` in the shipped defaults, a value just outside it is refused, naming the key."""
    refused = 0
    for table, keys in defaults().items():
        if not isinstance(keys, dict):
            continue
        for key, rng in keys.items():
            if not key.endswith("_range"):
                continue
            name = key[: -len("_range")]
            default = keys[name]
            lo, hi = rng
            bad = hi * 2 + 1 if hi > 0 else hi + 1
            value = [bad] * max(len(default), 1) if isinstance(default, list) else (int(bad) if isinstance(default, int) and not isinstance(default, bool) else float(bad))
            cfg = tmp_path / f"{table}_{name}.toml"
            text = repr(value).replace("'", '"') if not isinstance(value, list) else "[" + ", ".join(repr(v) for v in value) + "]"
            cfg.write_text(f"[{table}]\n{name} = {text}\n")
            rc = main(["run", "-i", "virtual", "-c", "never", "--config", str(cfg), "--no-log"])
            err = capsys.readouterr().err
            assert rc == 2, (table, name, err)
            assert f"{table}.{name}" in err
            refused += 1
    assert refused > 60 and no_bus == []


@pytest.mark.parametrize("text,named", [("[ekf]\nq_health = [1.0]\n", "ekf.q_health"),
                                        ("[ekf]\nr_sigma = [820.0, 12.4]\n", "ekf.r_sigma"),
                                        ("[signature]\nscale = [18.0, 28.0, 0.02]\n", "signature.scale")])
def test_a_list_of_the_wrong_length_is_exit_2_naming_the_key(tmp_path, capsys, no_bus, text, named):
    cfg = tmp_path / "user.toml"
    cfg.write_text(text)
    try:
        rc = main(["run", "-i", "virtual", "-c", "never", "--config", str(cfg), "--no-log", "--duration", "0.1"])
    except AssertionError:          # the no_bus recorder: the check came too late
        rc = None
    err = capsys.readouterr().err
    assert rc == 2 and named in err, err
