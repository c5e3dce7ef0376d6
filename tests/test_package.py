"""The package as a user installs it: a wheel carries the DBC and the default configuration."""

import subprocess
import sys
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def test_wheel_carries_the_dbc_and_finds_it_when_installed(tmp_path):
    out = tmp_path / "wheel"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(REPO)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    wheel = next(out.glob("apu_gateway-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    for need in ("gateway/_dbc/apu.dbc", "gateway/data/gateway.toml", "gateway/data/diagnosis.toml", "gateway/data/faults.toml",
                 "sim/types/apu131.toml"):
        assert need in names, need
    target = tmp_path / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    # run from elsewhere with only the installed copy first on the path: not the checkout
    code = ("import gateway, gateway.contract as c; db = c.load_database(); "
            "print(gateway.__file__); print(c.default_dbc_path()); print(len(db.messages))")
    r = subprocess.run([sys.executable, "-I", "-c", f"import sys; sys.path.insert(0, {str(target)!r}); {code}"],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    module_file, dbc, count = r.stdout.split()
    assert module_file.startswith(str(target)) and dbc.startswith(str(target))
    assert Path(dbc).read_bytes() == (REPO / "dbc" / "apu.dbc").read_bytes()
    assert int(count) == 13          # with DM2 and ACKM (issue 17)
