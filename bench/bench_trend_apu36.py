"""Prognostics on the second APU type (sim/types/apu36.toml), calibrated as a user would do it.

    APUGW_BENCH_JOBS=1 python bench/run.py --only trend_apu36 [--quick]

1. Healthy cycles of the type (12 units, 120 s each, over its own ambient and altitude range) are
   written as MCAP logs and `apugw calibrate` makes the type file from them ([model], the diagnosis'
   reference, [trend] schedules and [trend.correction]).
2. The type's limits are added to it as [trend.limits] (APU36_LIMITS: this type's "manual" values; the
   calibration does not fit limits, and the forecast refuses a type file without them).
3. bench_trend's degradation runs, scored the same way (alpha-lambda at half and three quarters of
   life, interval coverage, healthy units' crossings), on units of apu36 with the simulator's truth
   taken at those limits, through the gateway with that type file as its configuration.

Figures: prognostics_apu36_* (the names of bench_trend's with the type in them).
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

_spec = importlib.util.spec_from_file_location("bench_trend", Path(__file__).resolve().parent / "bench_trend.py")
bench_trend = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("bench_trend", bench_trend)
_spec.loader.exec_module(bench_trend)

APU_TYPE = "apu36"
# The type's limits: the healthy reference point reads about 725 K EGT, 319 kPa oil and 1.8 mm/s
# vibration on this type (ISA, 100 %, 45 kW, no bleed); the limits leave margins like the bench type's.
APU36_LIMITS = {"egt_running_limit_k": 905.0, "egt_start_limit_k": 1100.0, "start_time_limit_s": 60.0,
                "oil_pressure_min_kpa": 220.0, "vibration_max_mm_s": 4.5}
# shorter lives than at bench_trend.MODES on this type (its turbine margin lasts ~100 cycles at 2.5 K)
MODES = (("turbine", 3.5), ("oil_pump", 2.0), ("bearing", 0.05))
MODE_LIMIT = {"turbine": "egt_running_limit_k", "oil_pump": "oil_pressure_min_kpa", "bearing": "vibration_max_mm_s"}
HEALTHY_SEEDS = range(360001, 360013)


def calibrated_type_file(folder: Path, seeds=HEALTHY_SEEDS, duration_s: float = 120.0) -> Path:
    """Healthy logs of the type, `apugw calibrate` on them, the type's limits added: the type file."""
    from gateway.cli import main
    logs = []
    for s in seeds:
        p = folder / "healthy" / f"h{s}.mcap"
        with contextlib.redirect_stderr(io.StringIO()):
            assert main(["sim", "--apu-type", APU_TYPE, "--duration", str(duration_s), "--seed", str(s),
                         "-o", str(p)]) == 0
        logs.append(str(p))
    out = folder / f"{APU_TYPE}.toml"
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(["calibrate", *logs, "-o", str(out)])
    assert rc == 0, err.getvalue()[-2000:]
    out.write_text(out.read_text() + "\n[trend.limits]\n" + "".join(f"{k} = {v!r}\n" for k, v in APU36_LIMITS.items()))
    return out


def run(quick: bool = False, type_file: str | Path | None = None):
    with tempfile.TemporaryDirectory(prefix="apugw-bench-apu36-") as tmp:
        path = Path(type_file) if type_file else calibrated_type_file(Path(tmp))
        seeds = [11, 12, 13] if quick else [11, 12, 13, 14, 15, 16]
        return bench_trend.score_type(seeds, quick, apu_type=APU_TYPE, config_path=path,
                                      limits={m: APU36_LIMITS[k] for m, k in MODE_LIMIT.items()},
                                      healthy_seeds=(17,) if quick else (17, 18),
                                      healthy_cycles=20 if quick else 40, prefix="prognostics_apu36", modes=MODES)


if __name__ == "__main__":
    from bench.figure import Figure  # noqa: F401
    for f in run("--quick" in sys.argv, next((a for a in sys.argv[1:] if a.endswith(".toml")), None)):
        print(f)
