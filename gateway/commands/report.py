"""`apugw report LOG.mcap --out DIR`: PNG figures and a markdown summary of a gateway log."""

from __future__ import annotations

import sys


class ReportCommand:
    help = "figures (PNG) and a markdown summary of a gateway log (.mcap)"
    description = """\
Reads an MCAP log of `apugw run`, `apugw replay` or `apugw demo` and writes into DIR:
one PNG per measured parameter (measured, EKF estimate with a 2-sigma band, the truth when
the simulator was in the loop), start.png (rotor speed over the start), posteriors.png (the
fault posteriors over time with beta and the injected onset), nis.png (NIS with its
chi-square bound), and summary.md (duration, frames and errors, the fault-code timeline,
the detection delay, RMSE raw vs EKF against the truth). Prints the paths written.

examples:
  apugw report logs/demo-20250101-120000.mcap --out report/
  apugw report run.mcap --out out/ --beta 0.99
"""

    def add_arguments(self, parser):
        parser.add_argument("log", metavar="LOG.mcap", help="the gateway's MCAP log")
        parser.add_argument("--out", "-o", required=True, metavar="DIR", help="output folder (created)")
        parser.add_argument("--beta", type=float, default=0.95,
                            help="posterior threshold drawn and used for the posterior delay (default 0.95)")
        parser.add_argument("--nis-alpha", type=float, default=0.01,
                            help="significance of the NIS chi-square bound (default 0.01)")

    def run(self, args) -> int:
        from gateway.report.build import build_report

        r = build_report(args.log, args.out, beta=args.beta, nis_alpha=args.nis_alpha)
        for path in r["figures"].values():
            print(path)
        print(r["summary"])
        for p in r["problems"][:3]:
            print(f"apugw report: warning: {p}", file=sys.stderr)
        return 0
