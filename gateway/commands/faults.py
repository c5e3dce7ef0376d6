"""`apugw faults`: the fault catalogue (ATA 49 reference, J1939 SPN/FMI, severity, lamp, maintenance)."""

from __future__ import annotations

import argparse
import json
import sys

from gateway.errors import UsageError
from gateway.faults import FaultCatalogue


class FaultsCommand:
    help = "print the fault catalogue (ATA 49 references, J1939 DM1 SPN/FMI, severity, lamp, maintenance)"
    description = ("The hypotheses the classifier tells apart, with the codes the gateway puts in J1939 DM1 "
                   "(proprietary SPNs 520192-524287; FMI 0 above normal, 1 below normal, 2 erratic, "
                   "7 mechanical not responding, 11 root cause not known).")

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("what", nargs="?", choices=("catalogue", "history"), default="catalogue",
                            help="catalogue (default), or history: a unit's fault history (with --unit)")
        parser.add_argument("--json", action="store_true", help="print as JSON")
        parser.add_argument("--maintenance", action="store_true", help="add the maintenance text to the table")
        parser.add_argument("--unit", help="history: the APU serial number")
        parser.add_argument("--history", help="history: the fault history file (default logs/faults.sqlite)")

    def run(self, args: argparse.Namespace) -> int:
        cat = FaultCatalogue.default()
        if args.what == "history":
            return self._history(args, cat)
        if args.unit or args.history:
            raise UsageError("--unit / --history go with `apugw faults history`")
        if args.json:
            json.dump([e.as_dict() for e in cat], sys.stdout, indent=2)
            sys.stdout.write("\n")
            return 0
        cols = ["name", "ata", "spn", "fmi", "severity", "lamp", "description"]
        if args.maintenance:
            cols.append("maintenance")
        rows = [[("-" if getattr(e, c) is None else str(getattr(e, c))) for c in cols] for e in cat]
        widths = [max(len(c), *(len(r[i]) for r in rows)) for i, c in enumerate(cols)]
        print("  ".join(c.upper().ljust(w) for c, w in zip(cols, widths)).rstrip())
        for r in rows:
            print("  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip())
        return 0

    @staticmethod
    def _history(args, cat) -> int:
        from gateway.maintenance.history import DEFAULT_HISTORY, FaultHistory
        from gateway.maintenance.report import history_report
        if not args.unit:
            raise UsageError("apugw faults history: give --unit SN (the APU serial number)")
        with FaultHistory(args.history or DEFAULT_HISTORY, args.unit, write=False) as h:
            codes, freeze = h.memory()
            events, cycles = h.events(), h.cycles()
        if args.json:
            json.dump({"unit": args.unit, "codes": [dict(vars(c), ata=cat[c.fault].ata, lamp=cat[c.fault].lamp)
                                                    for c in codes],
                       "cycles": cycles, "freeze_frames": freeze, "events": events}, sys.stdout, indent=2)
            sys.stdout.write("\n")
            return 0
        print(f"fault history of unit {args.unit} ({args.history or DEFAULT_HISTORY})")
        for line in history_report(events, cycles, codes, freeze, cat):
            print(line)
        return 0
