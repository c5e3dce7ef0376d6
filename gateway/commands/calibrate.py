"""`apugw calibrate LOG... -o TYPE.toml`: a type file from healthy logs of one APU type."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gateway.errors import UsageError


class CalibrateCommand:
    help = "fit a type file (model, noise, reference, classifier spreads) from healthy logs of one APU type"
    description = """\
From recorded HEALTHY cycles of one APU type (.mcap .log .asc .blf .trc .csv, each a whole
start-run-shutdown cycle), fit everything the diagnosis needs for that type: the model and its
rated speed, the sensor noise, the type's healthy reference (by operating point and through the
start) with its unit-to-unit spread, and the classifier's healthy spreads. Every 4th log is held
out and replayed with the result: a fault raised there is a false alarm, and the spreads are
widened until none is. The file written is a --config for run, replay, evaluate and trend.

Never calibrate on the unit under test: use other units of the type (or the unit's own earlier,
healthy cycles, which `--unit SN` on replay/run keeps in the trend store as its history).

examples:
  apugw calibrate logs/healthy/*.mcap -o apu36.toml
  apugw replay suspect.mcap --config apu36.toml
"""

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("logs", nargs="+", help="recorded healthy cycles of the type")
        parser.add_argument("-o", "--output", help="write the type file here (default: print it)")
        parser.add_argument("--config", help="configuration TOML to start from")
        parser.add_argument("--hold-out", type=int, default=4, metavar="K",
                            help="hold every K-th log out for the false-alarm check (0: none; default 4)")

    def run(self, args: argparse.Namespace) -> int:
        from gateway.calibration.type_file import calibrate_type, type_toml
        from gateway.config import load_config

        if args.hold_out < 0:
            raise UsageError(f"--hold-out {args.hold_out}: must be >= 0")
        for p in args.logs:
            if not Path(p).is_file():
                raise UsageError(f"{p}: no such file")
        cfg = load_config(args.config)
        cal = calibrate_type(args.logs, cfg, hold_out=args.hold_out,
                             progress=lambda s: print(f"apugw calibrate: {s}", file=sys.stderr))
        text = type_toml(cal)
        load_config(None, _tables(text))                   # what is written must load as a config
        for q in cal.quality:
            print(q, file=sys.stderr)
        for w in cal.warnings:
            print(f"apugw calibrate: warning: {w}", file=sys.stderr)
        if cal.held_out:
            rate = cal.held_out_alarms / cal.held_out_hours if cal.held_out_hours else 0.0
            print(f"apugw calibrate: held-out check: {cal.held_out_alarms} false alarm(s) in "
                  f"{cal.held_out_hours:.2f} h ({rate:.2f}/h) of {len(cal.held_out)} healthy logs; spreads widened "
                  f"{cal.widened} time(s)", file=sys.stderr)
        if args.output:
            Path(args.output).write_text(text, encoding="utf-8")
            print(f"apugw calibrate: wrote {args.output} from {len(cal.sources)} logs", file=sys.stderr)
        else:
            sys.stdout.write(text)
        return 1 if cal.held_out and cal.held_out_alarms else 0


def _tables(text: str) -> dict:
    import tomllib
    return tomllib.loads(text)
