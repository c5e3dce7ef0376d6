"""The CLI explains itself, and bad usage ends with a clear message and exit code 2."""

import subprocess
import sys

import pytest

from gateway.cli import build_parser, main

COMMANDS = ["run", "replay", "demo", "sim", "play", "evaluate", "report", "monitor", "faults", "dbc", "fleet"]


def test_every_subcommand_is_registered_and_loads():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name in COMMANDS:
        assert name in sub.choices, name
        assert "unavailable" not in (sub.choices[name].description or ""), sub.choices[name].description


# the options the issues name for each command: the help must document every one of them
DOCUMENTED_OPTIONS = {
    "run": ["-i", "-c", "-b", "--fd", "--config", "--log", "--listen-only"],
    "replay": ["--log", "--realtime"],
    "report": ["--out"],
    "monitor": ["-i", "-c"],
    "evaluate": ["--cycles", "--faulty", "--seed", "--beta", "--mismatch", "--noise-scale", "--drop-rate",
                 "--jitter-ms", "--jobs", "--out", "--json", "--executor", "--scheduler"],
    "fleet": ["--store", "--history", "--workers", "--scheduler", "--unit-from", "--json", "--png"],
    "sim": ["--cycles", "--degrade"],
}


@pytest.mark.parametrize("cmd", [[]] + [[c] for c in COMMANDS])
def test_help_exits_zero_and_documents_the_options(cmd):
    r = subprocess.run([sys.executable, "-m", "gateway", *cmd, "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "usage: apugw" in r.stdout
    if not cmd:
        for name in COMMANDS:                      # the top-level help lists every subcommand
            assert name in r.stdout, name
        return
    words = set(r.stdout.replace(",", " ").replace("[", " ").replace("]", " ").split())
    missing = [o for o in DOCUMENTED_OPTIONS.get(cmd[0], []) if o not in words]
    assert not missing, f"apugw {cmd[0]} --help does not document {missing}"


def test_unknown_interface_is_exit_2(capsys):
    assert main(["run", "-i", "no_such_iface", "-c", "x", "--no-log", "--duration", "0.1"]) == 2
    err = capsys.readouterr().err
    assert "unknown interface 'no_such_iface'" in err and "virtual" in err


def test_missing_and_broken_dbc_are_exit_2(tmp_path, capsys):
    assert main(["run", "-i", "virtual", "-c", "x", "--dbc", str(tmp_path / "none.dbc"), "--no-log"]) == 2
    assert "none.dbc: DBC file not found" in capsys.readouterr().err
    broken = tmp_path / "broken.dbc"
    broken.write_text('VERSION ""\nBO_ 1 X: 8 A\n SG_ S : 0|99@1+ (1,0) [0|1] "" B\n')
    assert main(["replay", "whatever.log", "--dbc", str(broken)]) == 2
    assert "broken.dbc: cannot load DBC" in capsys.readouterr().err


def test_dbc_lacking_a_required_signal_is_named(tmp_path, capsys):
    from gateway.contract import default_dbc_path
    text = default_dbc_path().read_text().replace(" SG_ EGT : 32|16@1+ (0.1,0) [0|6500] \"K\" APU_GW\n", "")
    (tmp_path / "apu.dbc").write_text(text.replace('CM_ SG_ 320 EGT "Exhaust gas temperature. Raw 65535 = not available.";\n', ""))
    assert main(["dbc", "--dbc", str(tmp_path / "apu.dbc")]) == 2
    assert "signal APU_EngineData1.EGT is missing" in capsys.readouterr().err


def test_bad_config_is_named_before_the_bus(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[assembly]\nstep_s = -1.0\n")
    assert main(["run", "-i", "virtual", "-c", "x", "--config", str(cfg), "--no-log"]) == 2
    assert "assembly.step_s" in capsys.readouterr().err
    cfg.write_text("[assembly]\nno_such_key = 1\n")
    assert main(["run", "-i", "virtual", "-c", "x", "--config", str(cfg), "--no-log"]) == 2
    assert "unknown key 'assembly.no_such_key'" in capsys.readouterr().err
