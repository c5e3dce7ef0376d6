"""`apugw trend`: the trend store per APU serial number (add a log's trend records, show the trends).

    apugw trend add LOG.mcap [LOG2.mcap ...] --unit SN [--store FILE] [--cycle N] [--config TYPE.toml]
    apugw trend show --unit SN [--store FILE] [--png FILE] [--json] [--config TYPE.toml]

Cycle order (gateway.trend.cycles): a log whose clock is absolute sits at its start time; any other
log at the place given: --cycle N for the first log, N + 1 for the next, ..., or, without --cycle,
after the unit's newest cycle in argument order. The forecast needs the type's limits: a type file
(--config) without [trend.limits] is refused.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gateway.errors import UsageError
from gateway.trend.cycles import first_frame_time, log_cycle_key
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


def _cycle_number(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = -1
    if n < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: give a cycle number >= 0")
    return n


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
        a.add_argument("--cycle", type=_cycle_number, metavar="N",
                       help="cycle number of the first log (the next N+1, ...) when the logs' clocks are not "
                            "absolute (default: after the unit's newest cycle, in argument order)")
        s = sub.add_parser("show", help="print the unit's trend table and forecasts; --png plots them")
        s.add_argument("--png", metavar="FILE", help="plot each trended parameter, its limit and the forecast")
        s.add_argument("--json", action="store_true",
                       help="print every cycle's record and every forecast as one JSON document")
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
            for i, p in enumerate(paths):
                recs, replayed = trend_records_of_log(p, config)
                source = log_source_key(p)
                key = log_cycle_key(first_frame_time(p), None if args.cycle is None else args.cycle + i)
                n = store.add(unit, recs, source, key=key)
                got = store.source_key(unit, source)
                how = " (replayed through the gateway)" if replayed else ""
                where = "" if got is None else f", cycle key {got.value:.10g} ({got.basis})"
                print(f"{p}: {len(recs)} trend records{how}, {n} new for {unit}{where}")
        return 0

    def _show(self, args, unit: str, config: dict) -> int:
        from gateway.trend.view import check_type_limits, table_lines, trend_view
        check_type_limits(args.config)
        if not Path(args.store).is_file():
            raise UsageError(f"--store {args.store}: no trend store there (fill it with `apugw trend add`)")
        with TrendStore(args.store) as store:
            keyed = store.keyed_records(unit, "run")
        if not keyed:
            raise UsageError(f"--unit {unit}: no run records in {args.store}")
        view = trend_view(unit, keyed, config, args.store)
        if args.json:
            print(json.dumps(view, allow_nan=False))
        else:
            print("\n".join(table_lines(view)))
        if args.png:
            from gateway.trend.plot import plot_trends
            from gateway.trend.series import forecast_unit
            runs = [r for r, _, _ in keyed]
            out = plot_trends(runs, forecast_unit(config, runs), config, args.png, title=f"APU {unit}")
            print(f"plot -> {out}", file=sys.stderr if args.json else sys.stdout)
        return 0
