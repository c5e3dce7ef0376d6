"""`apugw run`: the live gateway on any python-can interface, until stopped."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from gateway.bus import add_bus_arguments, bus_kwargs, open_bus
from gateway.commands.common import add_common_arguments, default_log_path, load_inputs, open_log
from gateway.liveview.options import add_foxglove_arguments, open_live_view
from gateway.pipeline import Pipeline
from gateway.runtime.live import StopFlag, run_live, tune_socketcan
from gateway.stages import ShellState
from gateway.runtime.sinks import NullSink, TeeSink, TimelineSink
from gateway.maintenance.history import DEFAULT_HISTORY, FaultHistory
from gateway.maintenance.report import cycle_lines
from gateway.trend.store import DEFAULT_STORE, TrendStore, check_unit, log_source_key
from gateway.trend.unit_reference import load_history, remember_cycle


class RunCommand:
    help = "run the live gateway on a CAN bus (vcan, real hardware, virtual) until stopped"
    description = """\
Run the gateway live: receive the APU ECU's frames, decode, estimate, diagnose, transmit
GW_HealthStatus / GW_FaultProbabilities / GW_Estimates / GW_Heartbeat and J1939 DM1 fault
codes, and record everything to MCAP. Stop with Ctrl-C or SIGTERM (the log is closed properly).

examples:
  apugw run -i socketcan -c vcan0
  apugw run -i pcan -c PCAN_USBBUS1 -b 500000 --log logs/bench.mcap
  apugw run -i socketcan -c can0 --listen-only
  apugw run -i socketcan -c vcan0 --foxglove 8765      # and open ws://127.0.0.1:8765 in Foxglove
"""

    def add_arguments(self, parser):
        add_bus_arguments(parser)
        add_common_arguments(parser)
        parser.add_argument("--log", help="MCAP log path (default logs/run-<time>.mcap)")
        parser.add_argument("--no-log", action="store_true", help="do not record")
        parser.add_argument("--listen-only", action="store_true", help="transmit nothing (diagnose and log only)")
        parser.add_argument("--duration", type=float, help="stop after this many seconds")
        parser.add_argument("--unit", help="APU serial number: recorded in the log, the run's trend records go "
                                           "into the trend store (see `apugw trend`), its faults into the fault "
                                           "history (see `apugw faults history`)")
        parser.add_argument("--store", help="trend store (default logs/trend.sqlite)")
        parser.add_argument("--history", help="fault history of --unit (default logs/faults.sqlite; see "
                                              "`apugw faults history`)")
        parser.add_argument("-q", "--quiet", action="store_true", help="no timeline on stdout")
        add_foxglove_arguments(parser)

    def run(self, args) -> int:
        db, dbc_path, cfg = load_inputs(args, forecast=True)
        if args.unit:
            check_unit(args.unit)
        kw = bus_kwargs(args)
        log_path = None if args.no_log else (args.log or default_log_path("run"))
        view = open_live_view(args, db)  # an occupied port is found before the log and the bus are opened
        # the fault history and the log first: an unusable path is found before anything touches the bus
        try:
            history = FaultHistory(args.history or DEFAULT_HISTORY, args.unit) if args.unit else None
        except BaseException:
            if view is not None:
                view.stop()
            raise
        try:
            log = open_log(log_path, dbc_path, cfg, {"mode": "live", "bus": repr(kw), "unit": args.unit or "",
                                                     "listen_only": str(args.listen_only)})
        except BaseException:
            if history is not None:
                history.close()
            if view is not None:
                view.stop()
            raise
        try:
            bus = open_bus(**kw)
            info = tune_socketcan(bus)   # at once: frames queue from here on while the pipeline is built
        except BaseException:
            if log is not None:  # nothing was recorded: leave no empty log behind
                log.close()
                Path(log.path).unlink(missing_ok=True)
            if history is not None:
                history.close()
            if view is not None:
                view.stop()
            raise
        timeline = TimelineSink()
        sink = TeeSink(log if log is not None else NullSink(), timeline, view and view.sink)
        store_path = args.store or DEFAULT_STORE
        pipeline = Pipeline(db, cfg, sink, listen_only=args.listen_only, ts_source="bus",
                            unit_history=load_history(store_path, args.unit), history=history, unit=args.unit)
        if view is not None:
            pipeline.stats_sources["foxglove"] = view.stats
        first = [bus]

        def factory():
            if first:
                return first.pop()
            b = open_bus(**kw)
            tune_socketcan(b)
            return b

        shell = ShellState(log=log)   # the loop counts drops and transmit errors into it
        stop = StopFlag()
        stop.install()
        printed = 0

        def idle():
            nonlocal printed
            # the timeline is rebuilt (sorted) only when it has grown, not on every idle tick
            if args.quiet or len(timeline.health) + len(timeline.events) == printed:
                return
            lines = timeline.lines(0.0)
            for line in lines[printed:]:
                print(line, flush=True)
            printed = len(lines)

        print(f"apugw run: {kw or 'python-can config'}; log {log_path or 'off'}"
              f"{'; listen-only' if args.listen_only else ''}{'; rcvbuf %s' % info['rcvbuf'] if 'rcvbuf' in info else ''}",
              file=sys.stderr)
        if view is not None:
            print(f"apugw run: {view.startup_line()}", file=sys.stderr, flush=True)
        try:
            res = run_live(factory, pipeline, stop, clock=time.time, on_idle=idle, duration_s=args.duration,
                           shell=shell)
        finally:
            if log is not None:
                log.close()
            if history is not None:
                history.close()
            if view is not None:
                view.stop()
        idle()
        if not args.quiet:
            for line in cycle_lines(pipeline.maintenance.summaries):
                print(line, flush=True)
        if args.unit:
            source = log_source_key(log_path) if log is not None else f"live:{kw}:{time.time_ns()}"
            with TrendStore(store_path) as store:
                n = store.add(args.unit, pipeline.trend.records, source)
            print(f"apugw run: {n} trend record(s) of unit {args.unit} stored", file=sys.stderr)
            print(f"apugw run: {remember_cycle(store_path, args.unit, source, pipeline.diagnoser)}", file=sys.stderr)
        st = pipeline.stats
        print(f"apugw run: {st.frames_rx} frames received, {st.frames_tx} sent, {st.error_total()} frame errors, "
              f"{st.clashes} id clashes, {res.reconnects} reconnects, {shell.kernel_drops} dropped by the kernel "
              f"(received by {res.receiver}); health {pipeline.health_state}", file=sys.stderr)
        if log is not None and log.error:
            print(f"apugw run: the log could not be written completely: {log.error}", file=sys.stderr)
            return 1
        return 0
