"""`apugw sim`: run the bench ECU, into a file (.mcap .log .asc .blf) or onto a CAN bus at wall-clock timing."""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from gateway.bus import add_bus_arguments, bus_kwargs, open_bus
from gateway.contract import FAULTS, MEASURED_NAMES, default_dbc_path
from gateway.errors import UsageError
from gateway.liveview.options import add_foxglove_arguments, open_live_view
from sim.faults import SENSOR_KINDS
from sim.plant import known_types
from sim.scenario import DEFAULT_DURATION_S, Scenario, ScenarioRun, scenario_dict

FILE_SUFFIXES = (".mcap", ".log", ".asc", ".blf")


def _float(opt: str):
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{opt} {text!r}: not a number") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{opt} {text!r}: must be finite")
        return v
    return conv


class SimCommand:
    help = "run the bench ECU (APU plant, faults, DBC frames) into a file or onto a bus"
    description = (
        "Simulate one APU cycle (start, run, load steps, cool-down, shutdown) on the bench ECU and write\n"
        "its CAN frames to a file (.mcap with /sim/truth and /sim/labels; .log candump, .asc, .blf) or\n"
        "send them onto a python-can bus at wall-clock timing.\n\n"
        "  apugw sim --fault egt_overtemp --magnitude 40 -o logs/egt.mcap\n"
        "  apugw sim -i socketcan -c vcan0 --duration 60\n"
        "  apugw sim -i socketcan -c vcan0 --foxglove 8766   # its frames, decoded signals and truth, live\n")

    def add_arguments(self, p: argparse.ArgumentParser) -> None:
        p.add_argument("--fault", choices=("healthy",) + FAULTS, default="healthy", help="fault to inject")
        p.add_argument("--onset", type=_float("--onset"), metavar="S", help="fault onset, s (default: drawn)")
        p.add_argument("--magnitude", type=_float("--magnitude"), metavar="X",
                       help="fault magnitude in the fault's unit (default: drawn in the incipient range)")
        p.add_argument("--ramp", type=_float("--ramp"), metavar="S", help="fault ramp, s (default: drawn)")
        p.add_argument("--sensor", choices=MEASURED_NAMES, help="sensor_fault: which sensor")
        p.add_argument("--kind", choices=SENSOR_KINDS, help="sensor_fault: bias, drift or stuck")
        p.add_argument("--duration", type=_float("--duration"), default=DEFAULT_DURATION_S, metavar="S",
                       help=f"length of the run, s (default {DEFAULT_DURATION_S:g})")
        p.add_argument("--seed", type=int, default=0, help="random seed (profile, unit, noise, fault draws)")
        p.add_argument("--mismatch", type=_float("--mismatch"), default=0.03, metavar="F",
                       help="unit-to-unit parameter spread, fraction (default 0.03)")
        p.add_argument("--noise-scale", type=_float("--noise-scale"), default=1.0, metavar="K",
                       help="multiply every sensor noise by K (default 1)")
        p.add_argument("--jitter-ms", type=_float("--jitter-ms"), default=0.0, metavar="J",
                       help="Gaussian timestamp jitter, ms (default 0)")
        p.add_argument("--drop-rate", type=_float("--drop-rate"), default=0.0, metavar="P",
                       help="probability that a frame is lost (default 0)")
        p.add_argument("--t0", type=_float("--t0"), default=None, metavar="S",
                       help="timestamp of the first frame (default 0 for files, now for a bus)")
        p.add_argument("--apu-type", default="apu131", metavar="TYPE",
                       help=f"APU type: one of {', '.join(known_types())} (sim/types/NAME.toml), or a path to "
                            "such a .toml file (default apu131)")
        p.add_argument("--dbc", help="DBC file (default: the shipped dbc/apu.dbc)")
        p.add_argument("-o", "--output", metavar="FILE", help="write to FILE (.mcap .log .asc .blf) instead of a bus; "
                       "with --cycles a directory (DIR/cycle_0000.mcap ...) or a pattern with {cycle} (e.g. "
                       "logs/sn1_{cycle:04d}.mcap)")
        g = p.add_argument_group("degradation (N consecutive cycles of one unit, sim.degrade)")
        g.add_argument("--cycles", type=int, metavar="N", help="write N consecutive cycles of one unit (needs -o)")
        g.add_argument("--degrade", choices=("turbine", "oil_pump", "bearing"),
                       help="health parameter that worsens every cycle: turbine (egt_overtemp, K), oil_pump "
                            "(oil_pressure_drop, kPa), bearing (high_vibration, mm/s)")
        g.add_argument("--rate", type=_float("--rate"), metavar="X",
                       help="magnitude added per cycle, in the fault's unit (with --degrade)")
        g.add_argument("--scatter", type=_float("--scatter"), default=1.0, metavar="S",
                       help="cycle-to-cycle scatter of the magnitude, sd in cycles' worth of --rate (default 1)")
        add_bus_arguments(p)
        add_foxglove_arguments(p)

    def _scenario(self, args: argparse.Namespace, t0: float) -> Scenario:
        if args.seed < 0:
            raise UsageError(f"--seed {args.seed}: must be >= 0")
        fault = None if args.fault == "healthy" else args.fault
        if fault != "sensor_fault" and (args.sensor or args.kind):
            raise UsageError("--sensor/--kind: only with --fault sensor_fault")
        return Scenario(duration_s=args.duration, seed=args.seed, fault=fault, onset_s=args.onset,
                        ramp_s=args.ramp, magnitude=args.magnitude, sensor=args.sensor, kind=args.kind,
                        mismatch=args.mismatch, noise_scale=args.noise_scale, jitter_ms=args.jitter_ms,
                        drop_rate=args.drop_rate, t0=t0, apu_type=args.apu_type)

    def run(self, args: argparse.Namespace) -> int:
        if (args.foxglove is not None or args.foxglove_tls) and (args.output or args.cycles is not None):
            raise UsageError("--foxglove: only onto a bus (-i INTERFACE -c CHANNEL), not with -o/--cycles")
        if args.cycles is not None or args.degrade is not None or args.rate is not None:
            return self._cycles(args)
        if args.output:
            return self._to_file(args)
        try:
            return self._to_bus(args)
        except RuntimeError as exc:
            print(f"apugw sim: error: {exc}", file=sys.stderr)
            return 1

    # ------------------------------------------------------------------ degradation cycles
    def _cycles(self, args: argparse.Namespace) -> int:
        from sim.degrade import Degradation, degradation_plan
        if args.cycles is None or args.degrade is None or args.rate is None:
            raise UsageError("--cycles N, --degrade turbine|oil_pump|bearing and --rate X go together")
        if not args.output:
            raise UsageError("--cycles: give -o DIR or -o PATTERN with {cycle} (e.g. logs/deg_{cycle:04d}.mcap)")
        if args.fault != "healthy" or args.onset is not None or args.magnitude is not None or args.ramp is not None:
            raise UsageError("--cycles: the fault comes from --degrade (onset 0, magnitude growing by --rate)")
        out = args.output
        if "{" in out:
            try:
                paths = [Path(out.format(cycle=i)) for i in range(args.cycles)]
            except (KeyError, IndexError, ValueError) as exc:
                raise UsageError(f"-o {out}: the pattern may only use {{cycle}} (e.g. x_{{cycle:04d}}.mcap): {exc}") from None
            if len(set(paths)) != len(paths):
                raise UsageError(f"-o {out}: the pattern gives the same file for two cycles; put {{cycle}} in it")
        else:
            if Path(out).suffix.lower() in FILE_SUFFIXES:
                raise UsageError(f"-o {out}: with --cycles give a directory or a pattern with {{cycle}}")
            paths = [Path(out) / f"cycle_{i:04d}.mcap" for i in range(args.cycles)]
        for p in paths:
            if p.suffix.lower() != ".mcap":
                raise UsageError(f"-o {out}: degradation cycles are written as .mcap (with /sim/labels), not {p.suffix!r}")
        d = Degradation(args.degrade, args.rate, args.cycles, seed=args.seed,
                        duration_s=args.duration if args.duration != DEFAULT_DURATION_S else 70.0,
                        scatter=args.scatter, mismatch=args.mismatch, noise_scale=args.noise_scale,
                        apu_type=args.apu_type)
        plan = degradation_plan(d)
        for (sc, extra), path in zip(plan.cycles, paths):
            path.parent.mkdir(parents=True, exist_ok=True)
            if _record_mcap(ScenarioRun(sc, args.dbc), path, args.dbc, extra) is None:
                return 1
        print(f"apugw sim: {args.cycles} cycles of unit seed {args.seed}, {args.degrade} +{args.rate:g}/cycle, "
              f"limit reached at cycle {plan.life_cycles:.1f} (magnitude {plan.limit_magnitude:.4g}) -> "
              f"{paths[0].parent}", file=sys.stderr)
        return 0

    # ------------------------------------------------------------------ file
    def _to_file(self, args: argparse.Namespace) -> int:
        out = Path(args.output)
        suffix = out.suffix.lower()
        if suffix not in FILE_SUFFIXES:
            raise UsageError(f"-o {out}: unknown file type {suffix!r}; use one of {', '.join(FILE_SUFFIXES)}")
        sc = self._scenario(args, 0.0 if args.t0 is None else args.t0)
        run = ScenarioRun(sc, args.dbc)
        n = 0
        if suffix == ".mcap":
            n = _record_mcap(run, out, args.dbc)
            if n is None:
                return 1
        else:
            import can
            try:
                writer = can.Logger(str(out))
            except OSError as exc:
                raise UsageError(f"-o {out}: cannot write: {exc.strerror or exc}") from exc
            try:
                for kind, obj in run:
                    if kind == "frame":
                        writer.on_message_received(obj)
                        n += 1
            finally:
                writer.stop()
        lab = run.labels
        print(f"apugw sim: {n} frames, {sc.duration_s:g} s, fault {lab['fault']}"
              + (f" (onset {lab['onset_s']} s, magnitude {lab['magnitude']})" if lab["fault"] != "healthy" else "")
              + f" -> {out}", file=sys.stderr)
        return 0

    # ------------------------------------------------------------------ bus
    def _to_bus(self, args: argparse.Namespace) -> int:
        kw = bus_kwargs(args)
        if "interface" not in kw and "channel" not in kw:
            raise UsageError("give -o FILE, or a bus: -i INTERFACE -c CHANNEL (e.g. -i socketcan -c vcan0)")
        t_wall0 = time.time() if args.t0 is None else args.t0
        sc = self._scenario(args, t_wall0)
        view = self._live_view(args)
        try:
            bus = open_bus(**kw)
        except BaseException:
            if view is not None:
                view.stop()
            raise
        n = late_max = 0.0
        try:
            start = time.perf_counter()
            run = ScenarioRun(sc, args.dbc)
            if view is not None:
                view.sink.json("/sim/labels", run.labels.get("t", sc.t0), run.labels)
            for kind, msg in run:
                if kind != "frame":
                    if view is not None and kind == "truth":
                        view.sink.json("/sim/truth", msg["t"], msg)
                    continue
                # absolute schedule: each frame at start + (its timestamp - t0), never sleep drift
                due = start + (msg.timestamp - sc.t0)
                while True:
                    wait = due - time.perf_counter()
                    if wait <= 0:
                        break
                    time.sleep(wait if wait < 0.002 else wait - 0.001)
                late_max = max(late_max, time.perf_counter() - due)
                try:
                    bus.send(msg)
                except Exception as exc:  # can.CanError and OS errors: the bus refused the frame
                    raise RuntimeError(f"bus send failed at frame {int(n)} (id 0x{msg.arbitration_id:X}): {exc}") from exc
                n += 1
                if view is not None:
                    view.sink.frame(msg, "tx", "host")
        finally:
            bus.shutdown()
            if view is not None:
                view.stop()
        print(f"apugw sim: sent {int(n)} frames, worst lateness {late_max * 1000:.2f} ms", file=sys.stderr)
        return 0

    @staticmethod
    def _live_view(args: argparse.Namespace):
        """The live view of the bench ECU (its frames, their decoded signals, /sim/truth), or None."""
        from gateway.contract import load_database
        from gateway.recording import schemas
        if args.foxglove is None and not args.foxglove_tls:
            return None
        db = load_database(Path(args.dbc) if args.dbc else default_dbc_path())
        view = open_live_view(args, db)
        view.sink.add_channel("/sim/truth", schemas.sim_truth())
        view.sink.add_channel("/sim/labels", schemas.sim_labels())
        print(f"apugw sim: {view.startup_line()}", file=sys.stderr, flush=True)
        return view


def _record_mcap(run, path: Path, dbc: str | None, extra_labels: dict | None = None) -> int | None:
    """One scenario into an MCAP file: its frames (rx, recorded time), /sim/truth and /sim/labels
    (with `extra_labels` merged in). The number of frames, or None when the log failed (said on stderr)."""
    from gateway.recording import McapLog
    from gateway.recording import schemas
    n = 0
    with McapLog(path, dbc_path=dbc or default_dbc_path(),
                 metadata={"scenario": scenario_dict(run.scenario)}) as log:
        log.add_channel("/sim/truth", schemas.sim_truth())
        log.add_channel("/sim/labels", schemas.sim_labels())
        for kind, obj in run:
            if kind == "frame":
                log.frame(obj, direction="rx", ts_source="recorded")
                n += 1
            else:
                log.json("/sim/truth", obj["t"], obj)
        labels = dict(run.labels)
        labels.update(extra_labels or {})
        log.json("/sim/labels", labels["t"], labels)
        if log.failed:
            print(f"apugw sim: error: {path}: {log.error}", file=sys.stderr)
            return None
    return n
