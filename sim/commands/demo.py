"""`apugw demo`: a simulated APU ECU and the gateway in one process on python-can's virtual bus."""

from __future__ import annotations

import os
import sys
import time

import can

from gateway.commands.common import add_common_arguments, default_log_path, load_inputs, open_log
from gateway.errors import UsageError
from gateway.stages import ShellState
from gateway.evaluation.rmse import rmse_table
from gateway.liveview.options import add_foxglove_arguments, open_live_view, pace
from gateway.maintenance.report import cycle_lines, faults_in
from gateway.pipeline import CollectingSink, Pipeline
from gateway.recording import schemas
from gateway.runtime.sinks import TeeSink, TimelineSink


class DemoCommand:
    help = "run a simulated APU start-run-shutdown with a fault injected, through the gateway on a virtual bus"
    description = """\
Runs the bench ECU (sim/) and the gateway in one process on python-can's `virtual`
interface: the ECU's frames go onto the bus, the gateway decodes, estimates, diagnoses
and puts its own frames back, and everything is recorded to logs/demo-<time>.mcap.
By default one start-run-shutdown cycle with a fault injected mid-run, as fast as the
CPU allows. Prints what the gateway concluded (computed, compared with the injected truth).

examples:
  apugw demo
  apugw demo --fault oil_pressure_drop --magnitude 60 --seed 7
  apugw demo --fault healthy --realtime
  apugw demo --foxglove            # watch it in Foxglove at ws://127.0.0.1:8765, in real time
"""

    def add_arguments(self, parser):
        add_common_arguments(parser)
        parser.add_argument("--fault", default="egt_overtemp",
                            help="fault to inject (a name from `apugw faults`, or healthy); default egt_overtemp")
        parser.add_argument("--onset", type=float, help="fault onset in s (default: mid-run)")
        parser.add_argument("--magnitude", type=float, help="fault magnitude (default: drawn in the incipient range)")
        parser.add_argument("--duration", type=float, default=150.0, help="cycle length in s (default 150)")
        parser.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
        parser.add_argument("--realtime", action="store_true", help="run at wall-clock speed")
        parser.add_argument("--log", help="MCAP output (default logs/demo-<time>.mcap)")
        parser.add_argument("-q", "--quiet", action="store_true", help="print only the summary")
        add_foxglove_arguments(parser, pacing=True)

    def run(self, args) -> int:
        from sim.scenario import Scenario, ScenarioRun

        db, dbc_path, cfg = load_inputs(args, forecast=True)
        fault = None if args.fault in (None, "healthy", "none") else args.fault
        try:
            sc = Scenario(duration_s=args.duration, seed=args.seed, fault=fault,
                          onset_s=args.onset if args.onset is not None else (None if fault is None else 0.5 * args.duration),
                          magnitude=args.magnitude)
        except (ValueError, TypeError) as exc:
            raise UsageError(str(exc)) from exc
        log_path = args.log or default_log_path("demo")
        view = open_live_view(args, db)   # an occupied port is found before the log file is made
        try:
            log = open_log(log_path, dbc_path, cfg, {"mode": "demo", "seed": str(args.seed), "fault": args.fault})
        except BaseException:
            if view is not None:
                view.stop()
            raise
        sim_out = TeeSink(log, view and view.sink)   # the simulator's own channels: logged (and served)
        sim_out.add_channel("/sim/truth", schemas.sim_truth())
        sim_out.add_channel("/sim/labels", schemas.sim_labels())
        timeline = TimelineSink()
        collect = CollectingSink(keep_frames=False, topics={"/apu/measurement", "/apu/estimate"})
        pipeline = Pipeline(db, cfg, TeeSink(log, timeline, collect, view and view.sink), ts_source="bus")
        shell = ShellState(log=log)
        speed = pace(args)
        if view is not None:
            pipeline.stats_sources["foxglove"] = view.stats
            print(f"apugw demo: {view.startup_line()}", file=sys.stderr, flush=True)
            if args.foxglove_wait and not view.server.wait_for_subscriber(args.foxglove_wait):
                print(f"apugw demo: no Foxglove client subscribed within {args.foxglove_wait:g} s; starting",
                      file=sys.stderr)
        channel = f"apugw-demo-{os.getpid()}"
        # preserve_timestamps: the frames keep the ECU's (simulated) send time, so the gateway's
        # clock is the ECU's even when the demo runs faster than real time
        ecu = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        gw = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        truth: list[dict] = []
        sent = 0
        seen_by_ecu = 0
        wall0 = time.perf_counter()
        t_first = None
        try:
            run = ScenarioRun(sc)
            labels = run.labels
            sim_out.json("/sim/labels", labels.get("t", 0.0), labels)
            for kind, item in run:
                if kind == "truth":
                    truth.append(item)
                    sim_out.json("/sim/truth", item["t"], item)
                    continue
                if kind == "labels":
                    labels = item
                    sim_out.json("/sim/labels", item.get("t", 0.0), item)
                    continue
                if speed:
                    if t_first is None:
                        t_first = item.timestamp
                    delay = (item.timestamp - t_first) / speed - (time.perf_counter() - wall0)
                    if delay > 0:
                        time.sleep(delay)
                ecu.send(item)
                sent += 1
                while (m := gw.recv(0)) is not None:
                    for f in pipeline.on_frame(m, shell):
                        gw.send(f)
                while ecu.recv(0) is not None:  # the gateway's frames, as the ECU's side of the bus sees them
                    seen_by_ecu += 1
            pipeline.finish(shell)
        finally:
            ecu.shutdown()
            gw.shutdown()
            log.close()
            if view is not None:
                view.stop()
        wall = time.perf_counter() - wall0
        labels = run.labels  # complete (start_complete_s) once the run has been iterated
        self._summary(args, pipeline, timeline, collect, truth, labels, sent, seen_by_ecu, wall, log_path, log)
        return 0 if not log.error else 1

    @staticmethod
    def _summary(args, pipeline, timeline, collect, truth, labels, sent, seen_by_ecu, wall, log_path, log):
        st = pipeline.stats
        out = sys.stdout
        if not args.quiet:
            for line in timeline.lines(0.0):
                print(line, file=out)
        fault = labels.get("fault", "healthy")
        onset = labels.get("onset_s")
        print("", file=out)
        print(f"apugw demo: seed {args.seed}, {labels.get('duration_s', args.duration):.0f} s cycle, injected "
              + ("no fault" if fault == "healthy" else
                 f"{fault} at {onset:.1f} s (magnitude {labels.get('magnitude')})"), file=out)
        print(f"  bus: {sent:,} ECU frames sent, {st.frames_rx:,} received by the gateway, {st.frames_tx:,} gateway "
              f"frames sent ({seen_by_ecu:,} seen on the bus), {st.error_total()} frame errors, {st.vectors:,} "
              f"measurement vectors, {wall:.2f} s wall", file=out)
        raised = [h for h in timeline.health if h.get("event") and h["event"]["kind"] == "raised"]
        if raised:
            for h in raised:
                ev = h["event"]
                delay = "" if onset is None or fault == "healthy" else f", {h['t'] - onset:+.1f} s after onset"
                verdict = "matches the injected fault" if ev["fault"] == fault else \
                    ("FALSE ALARM" if fault == "healthy" else f"injected was {fault}")
                print(f"  diagnosis: {ev['fault']} raised at {h['t']:.1f} s{delay} (SPN {ev['spn']} FMI {ev['fmi']}): "
                      f"{verdict}", file=out)
        else:
            print("  diagnosis: no fault raised" + ("" if fault == "healthy" else f" (MISSED {fault})"), file=out)
        faults = faults_in(pipeline.maintenance.summaries)
        print(f"  final health state {pipeline.health_state}; "
              + (f"active in the cycle: {', '.join(faults)} (now previously active: DM2)" if faults
                 else "no fault active in the cycle"), file=out)
        for line in cycle_lines(pipeline.maintenance.summaries):
            print("  " + line, file=out)
        table = rmse_table(collect.records.get("/apu/measurement", []), collect.records.get("/apu/estimate", []), truth)
        for n, r in table.items():
            print(f"  RMSE {n:13s} raw {r['raw']:9.2f}  EKF {r['ekf']:9.2f}  ({r['reduction_pct']:.1f} % lower)", file=out)
        print(f"  log: {log_path}" + (f" (INCOMPLETE: {log.error})" if log.error else ""), file=out)
