"""`apugw trend`: the trend store per APU serial number (add a log's trend records, show the trends).

    apugw trend add LOG.mcap [LOG2.mcap ...] --unit SN [--store FILE]
    apugw trend show --unit SN [--store FILE] [--png FILE] [--config FILE]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from gateway.errors import UsageError
from gateway.trend.store import DEFAULT_STORE, TrendStore, check_unit, log_source_key


def trend_records_of_log(path: Path, config: dict) -> tuple[list[dict], bool]:
    """The log's /apu/trend records; a log without them (e.g. the simulator's, or recorded by another
    tool) is replayed through the gateway pipeline with the TrendMonitor. -> (records, replayed)."""
    from gateway.recording.reader import iter_json
    recs = list(iter_json(path, "/apu/trend"))
    if recs:
        return recs, False
    from gateway.contract import load_database
    from gateway.pipeline import CollectingSink, Pipeline
    from gateway.recording.logfiles import read_frames
    sink = CollectingSink(keep_frames=False, topics={"/apu/trend"})
    pipe = Pipeline(load_database(), config, sink, listen_only=True, ts_source="recorded")
    problems: list = []
    for msg in read_frames(path, problems):
        pipe.on_frame(msg)
    pipe.finish()
    return sink.records.get("/apu/trend", []), True


def _fmt(v, nd=1) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{nd}f}"


class TrendCommand:
    help = "trend store per APU serial number: add logs' trend records, show trends and cycles-to-limit"
    description = (
        "Per-cycle trend records (/apu/trend: corrected EGT margin, oil pressure and vibration at 100 %,\n"
        "start EGT and time, health parameters) kept per unit serial number in one SQLite file, and\n"
        "the forecast cycles until each parameter reaches its limit (gateway/data/trend.toml).\n\n"
        "  apugw trend add logs/run.mcap --unit SN1234\n"
        "  apugw trend show --unit SN1234 --png logs/SN1234-trend.png\n")

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        sub = parser.add_subparsers(dest="trend_action", metavar="{add,show}")
        sub.required = True
        a = sub.add_parser("add", help="add the trend records of one or more logs (a log added twice counts once)")
        a.add_argument("logs", nargs="+", metavar="LOG.mcap")
        s = sub.add_parser("show", help="print the unit's trend table and forecasts; --png plots them")
        s.add_argument("--png", metavar="FILE", help="plot each trended parameter, its limit and the forecast")
        for p in (a, s):
            p.add_argument("--unit", required=True, metavar="SN", help="APU serial number")
            p.add_argument("--store", default=str(DEFAULT_STORE), metavar="FILE",
                           help=f"trend store (default {DEFAULT_STORE})")
            p.add_argument("--config", metavar="FILE", help="configuration TOML (limits, trend settings)")

    def run(self, args: argparse.Namespace) -> int:
        from gateway.config import load_config
        config = load_config(args.config)
        unit = check_unit(args.unit)
        if args.trend_action == "add":
            return self._add(args, unit, config)
        return self._show(args, unit, config)

    def _add(self, args, unit: str, config: dict) -> int:
        paths = [Path(p) for p in args.logs]
        for p in paths:
            if not p.is_file():
                raise UsageError(f"{p}: no such log file")
        with TrendStore(args.store) as store:
            for p in paths:
                recs, replayed = trend_records_of_log(p, config)
                n = store.add(unit, recs, log_source_key(p))
                how = " (replayed through the gateway)" if replayed else ""
                print(f"{p}: {len(recs)} trend records{how}, {n} new for {unit}")
        return 0

    def _show(self, args, unit: str, config: dict) -> int:
        from gateway.trend.series import PARAMETERS, forecast_unit
        if not Path(args.store).is_file():
            raise UsageError(f"--store {args.store}: no trend store there (fill it with `apugw trend add`)")
        with TrendStore(args.store) as store:
            runs = store.records(unit, "run")
        if not runs:
            raise UsageError(f"--unit {unit}: no run records in {args.store}")
        cols = list(PARAMETERS)
        print(f"unit {unit}: {len(runs)} cycles ({args.store})")
        head = ["cycle", "t"] + cols + ["alarms"]
        rows = []
        for i, r in enumerate(runs):
            rows.append([str(i), _fmt(r.get("t"), 0)] + [_fmt(r.get(c)) for c in cols] + [",".join(r.get("alarms") or []) or "-"])
        widths = [max(len(h), *(len(r[j]) for r in rows)) for j, h in enumerate(head)]
        print("  ".join(h.ljust(w) for h, w in zip(head, widths)).rstrip())
        for r in rows:
            print("  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip())
        fcs = forecast_unit(config, runs)
        print("\ncycles to limit (from the newest cycle):")
        for k, c in fcs.items():
            p = PARAMETERS[k]
            slope = "" if c.slope_per_cycle is None else f", trend {c.slope_per_cycle:+.3g} {p.unit}/cycle"
            print(f"  {k:22s} limit {'>=' if p.direction == 'min' else '<='} {p.limit(config):g} {p.unit}: "
                  f"{c.text()}{slope}")
        if args.png:
            from gateway.trend.plot import plot_trends
            out = plot_trends(runs, fcs, config, args.png, title=f"APU {unit}")
            print(f"plot -> {out}")
        return 0
