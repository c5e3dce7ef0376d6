"""`apugw replay`: a recorded file through the same pipeline, as fast as the CPU allows."""

from __future__ import annotations

import sys
from pathlib import Path

from gateway.commands.common import add_common_arguments, load_inputs, open_log
from gateway.errors import UsageError
from gateway.liveview.options import add_foxglove_arguments, open_live_view, pace
from gateway.pipeline import Pipeline
from gateway.runtime.replay import replay_file
from gateway.stages import ShellState
from gateway.runtime.sinks import NullSink, TeeSink, TimelineSink
from gateway.maintenance.history import DEFAULT_HISTORY, FaultHistory
from gateway.maintenance.report import cycle_lines
from gateway.trend.store import DEFAULT_STORE, TrendStore, check_unit, log_source_key
from gateway.trend.unit_reference import load_history, remember_cycle


def _sha256(path: Path) -> str:
    import hashlib
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class ReplayCommand:
    help = "run a recorded .mcap/.log/.asc/.blf/.trc/.csv through the gateway and print the diagnosis timeline"
    description = """\
Replay a recorded file through the same pipeline that runs live (decode, E2E checks,
EKF, classifier, fault codes), as fast as the CPU allows (--realtime for recorded speed).
Prints the diagnosis timeline: fault codes raised and cleared, with times, SPN and FMI.

examples:
  apugw replay logs/demo-20261213-140000.mcap --log logs/replayed.mcap
  apugw replay bench.log            # candump -L format
  apugw replay logs/egt.mcap --foxglove --speed 5   # watch it in Foxglove at 5x
"""

    def add_arguments(self, parser):
        parser.add_argument("file", help="recorded file: .mcap .log .asc .blf .trc .csv")
        add_common_arguments(parser)
        parser.add_argument("--log", help="write the replay's own MCAP log here")
        parser.add_argument("--realtime", action="store_true", help="pace the frames at their recorded timing")
        parser.add_argument("--include-tx", action="store_true",
                            help="also feed frames the recording marks as transmitted (normally skipped)")
        parser.add_argument("--json", action="store_true", help="print the timeline as JSON lines")
        parser.add_argument("--unit", help="APU serial number: the diagnosis' reference is narrowed by the unit's "
                                           "healthy history in the trend store, and the replay's trend records "
                                           "(and, if healthy, its reference record) go into it")
        parser.add_argument("--store", help="trend store (default logs/trend.sqlite)")
        parser.add_argument("--history", help="fault history of --unit (default logs/faults.sqlite; see "
                                              "`apugw faults history`)")
        add_foxglove_arguments(parser, pacing=True)

    def run(self, args) -> int:
        db, dbc_path, cfg = load_inputs(args, forecast=True)
        if args.unit:
            check_unit(args.unit)
        src = Path(args.file)
        if not src.is_file():
            raise UsageError(f"{src}: no such file")
        if args.log and Path(args.log).resolve() == src.resolve():
            raise UsageError(f"--log {args.log}: would overwrite the file being replayed")
        view = open_live_view(args, db)   # an occupied port is found before the log file is made
        try:
            history = FaultHistory(args.history or DEFAULT_HISTORY, args.unit) if args.unit else None
        except BaseException:
            if view is not None:
                view.stop()
            raise
        try:
            log = open_log(args.log, dbc_path, cfg, {"mode": "replay", "source": str(src), "unit": args.unit or ""})
        except BaseException:
            if history is not None:
                history.close()
            if view is not None:
                view.stop()
            raise
        timeline = TimelineSink()
        store_path = args.store or DEFAULT_STORE
        pipeline = Pipeline(db, cfg, TeeSink(log if log is not None else NullSink(), timeline,
                                             view and view.sink), ts_source="recorded",
                            unit_history=load_history(store_path, args.unit), history=history, unit=args.unit)
        if view is not None:
            pipeline.stats_sources["foxglove"] = view.stats
            print(f"apugw replay: {view.startup_line()}", file=sys.stderr, flush=True)
            if args.foxglove_wait and not view.server.wait_for_subscriber(args.foxglove_wait):
                print(f"apugw replay: no Foxglove client subscribed within {args.foxglove_wait:g} s; replaying",
                      file=sys.stderr)
        try:
            res = replay_file(src, pipeline, speed=pace(args), include_tx=args.include_tx,
                              shell=ShellState(log=log))
        except UsageError:
            if log is not None:
                log.close()
                print(f"apugw replay: the output log {args.log} holds only what was processed before the error",
                      file=sys.stderr)
            raise
        finally:
            if log is not None:
                log.close()
            if history is not None:
                history.close()
            if view is not None:
                view.stop()
        for p in res.problems:
            print(f"apugw replay: {p}", file=sys.stderr)
        t0 = res.first_t or 0.0
        if args.json:
            import json
            for h in timeline.health:
                print(json.dumps(dict(h, t_rel=h["t"] - t0)))
            for s in pipeline.maintenance.summaries:
                print(json.dumps(dict(s, kind="cycle_summary")))
        else:
            forecasts = [(e.t, e.text()) for e in pipeline.trend.events()]
            for line in timeline.lines(t0, forecasts):
                print(line)
            for line in cycle_lines(pipeline.maintenance.summaries, t0):
                print(line)
        if args.unit and res.frames:
            source = log_source_key(src) if src.suffix == ".mcap" else "file-sha256:" + _sha256(src)
            with TrendStore(store_path) as store:
                n = store.add(args.unit, pipeline.trend.records, source)
            print(f"apugw replay: {n} trend record(s) of unit {args.unit} stored", file=sys.stderr)
            print(f"apugw replay: {remember_cycle(store_path, args.unit, source, pipeline.diagnoser)}", file=sys.stderr)
        st = pipeline.stats
        rate = res.frames / res.wall_s if res.wall_s > 0 else 0.0
        print(f"apugw replay: {res.frames:,} frames in {res.wall_s:.2f} s ({rate:,.0f} frames/s), "
              f"{st.vectors:,} measurement vectors, {st.error_total()} frame errors "
              f"({', '.join(f'{k} {v}' for k, v in sorted(st.errors.items())) or 'none'}), "
              f"{len(res.problems)} unreadable lines; final health {pipeline.health_state}", file=sys.stderr)
        if log is not None and log.error:
            print(f"apugw replay: the output log is incomplete: {log.error}", file=sys.stderr)
            return 1
        if res.frames == 0:
            raise UsageError(f"{src}: no frames could be read")
        return 0
