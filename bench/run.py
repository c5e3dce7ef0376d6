"""Benchmarks: each figure printed beside the baseline measured in the same run.

    python bench/run.py [--json FILE] [--only NAME ...] [--quick]

Every `bench/bench_*.py` module exposes `run(quick: bool) -> list[Figure]`; a
Figure is (name, value, baseline_name, baseline_value, note). Names carry their
unit (`_us`, `_ms`, `_s`, `_fps`). `--json FILE` writes one flat object, figure
name -> number, baselines included. Figures are measurements, never pass/fail.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))


from bench.figure import Figure  # noqa: E402,F401 (modules may still look it up on __main__)


def _modules(only: list[str] | None):
    for f in sorted(HERE.glob("bench_*.py")):
        short = f.stem[len("bench_"):]
        if only and short not in only:
            continue
        spec = importlib.util.spec_from_file_location(f.stem, f)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[f.stem] = mod  # dataclasses in the module look themselves up there
        spec.loader.exec_module(mod)
        yield short, mod


def _fmt(v):
    if v is None:
        return "-"
    if isinstance(v, float) and (math.isnan(v) or math.isinf(v)):
        return str(v)
    if abs(v) >= 1000:
        return f"{v:,.0f}"
    return f"{v:.4g}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", metavar="FILE", help="write the figures as one flat JSON object")
    ap.add_argument("--only", nargs="*", help="run only these modules (bench_<NAME>.py)")
    ap.add_argument("--quick", action="store_true", help="shorter runs (smoke check; figures are noisier)")
    args = ap.parse_args(argv)
    flat: dict[str, float] = {}
    print(f"{'figure':34s} {'value':>14s}   {'baseline':34s} {'value':>14s}  note")
    for short, mod in _modules(args.only):
        t0 = time.perf_counter()
        try:
            figures = mod.run(quick=args.quick)
        except Exception as exc:  # one broken benchmark must not hide the others
            print(f"{short}: FAILED: {exc!r}")
            continue
        for f in figures:
            flat[f.name] = f.value
            if f.baseline_name:
                flat[f.baseline_name] = f.baseline_value
            print(f"{f.name:34s} {_fmt(f.value):>14s}   {(f.baseline_name or ''):34s} "
                  f"{_fmt(f.baseline_value):>14s}  {f.note}")
        print(f"  ({short}: {time.perf_counter() - t0:.1f} s)")
    if args.json:
        Path(args.json).write_text(json.dumps(flat, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
