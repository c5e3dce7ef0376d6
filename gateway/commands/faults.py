"""`apugw faults`: the fault catalogue (ATA 49 reference, J1939 SPN/FMI, severity, lamp, maintenance)."""

from __future__ import annotations

import argparse
import json
import sys

from gateway.faults import FaultCatalogue


class FaultsCommand:
    help = "print the fault catalogue (ATA 49 references, J1939 DM1 SPN/FMI, severity, lamp, maintenance)"
    description = ("The hypotheses the classifier tells apart, with the codes the gateway puts in J1939 DM1 "
                   "(proprietary SPNs 520192-524287; FMI 0 above normal, 1 below normal, 2 erratic, "
                   "7 mechanical not responding, 11 root cause not known).")

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--json", action="store_true", help="print the catalogue as JSON")
        parser.add_argument("--maintenance", action="store_true", help="add the maintenance text to the table")

    def run(self, args: argparse.Namespace) -> int:
        cat = FaultCatalogue.default()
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
