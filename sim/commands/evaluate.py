"""`apugw evaluate`: the paper's experiment (Tables 1 and 2, ROC/AUC) through the real CAN path."""

from __future__ import annotations

import gc
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path

from gateway.commands.common import add_common_arguments, load_inputs
from gateway.config import strip_ranges
from gateway.contract import FAULTS
from gateway.errors import UsageError
from gateway.evaluation.metrics import CycleOutcome, by_group, summarise
from sim.faults import ONSET_PHASES

PAPER = {"accuracy": 0.9583, "sensitivity": 0.95, "specificity": 0.9625, "ppv": 0.927, "npv": 0.975, "auc": 0.956,
         "confusion": {"tp": 38, "fp": 3, "fn": 2, "tn": 77},
         "rmse": {"rotor_speed": (820.0, 290.0, 64.6), "egt": (12.4, 4.1, 66.9), "oil_pressure": (18.7, 6.3, 66.3)}}
UNITS = {"rotor_speed": "rpm", "egt": "K", "oil_pressure": "kPa"}

_CFG = None
_PROTO = None


def _use(cfg, proto):
    """The configuration and protocol _work runs its cycles with, in this process."""
    global _CFG, _PROTO
    _CFG, _PROTO = cfg, proto


def _init(cfg, proto):
    """Each worker's start."""
    _use(cfg, proto)
    _cycles_gc()


def _cycles_gc() -> tuple:
    """A cycle allocates millions of short-lived objects that hold no reference cycles (frames,
    vectors, lists of floats; reference counting frees them). At CPython's default the cyclic
    collector scans the young generation every 700 net allocations and finds nothing: ~4 % of a
    cycle's instructions. Every 20,000 instead, with what is loaded by now moved out of its way.
    Returns the thresholds it replaced."""
    old = gc.get_threshold()
    gc.freeze()
    gc.set_threshold(20000, 10, 10)
    return old


def _work(job):
    from sim.experiment import run_cycle
    spec, traces, history = job
    return run_cycle(spec, _PROTO, _CFG, traces=traces, history=history)


def _run_jobs(jobs: list, cfg, proto, args, on_result, label: str) -> None:
    """Every job through _work, in this process (--jobs 1 on the pool) or on _cycle_executor's;
    on_result(result) as each ends."""
    wall0 = time.perf_counter()
    if args.jobs == 1 and args.executor == "pool" and not args.scheduler:
        _use(cfg, proto)
        old = _cycles_gc()
        try:
            for k, j in enumerate(jobs):
                on_result(_work(j))
                _progress(k + 1, len(jobs), wall0, label)
        finally:                       # this process goes on (a test, a notebook): as it was
            gc.unfreeze()
            gc.set_threshold(*old)
        return
    with _cycle_executor(args, cfg, proto) as ex:
        futs = [ex.submit(_work, j) for j in jobs]
        for k, f in enumerate(as_completed(futs)):
            on_result(f.result())
            _progress(k + 1, len(jobs), wall0, label)


def _write_healthy_log(job) -> str:
    """One healthy calibration cycle of the protocol's type (a new unit each) as an MCAP file."""
    from sim.commands.sim import _record_mcap
    from sim.scenario import ScenarioRun, random_scenario
    seed, path, proto = job
    sc = random_scenario(seed, fault=None, duration_s=proto.duration_s, mismatch=proto.mismatch,
                         apu_type=proto.apu_type, noise_scale=proto.noise_scale)
    if _record_mcap(ScenarioRun(sc), Path(path), None) is None:
        raise RuntimeError(f"{path}: could not be written")
    return path


def calibrate_first(proto, n: int, folder: Path, n_jobs: int) -> dict:
    """`apugw calibrate` on n healthy cycles of proto.apu_type (seeds apart from the test seeds); the
    configuration the type file it wrote gives."""
    import numpy as np

    from gateway.calibration.type_file import calibrate_type, type_toml
    from gateway.config import load_config
    folder.mkdir(parents=True, exist_ok=True)
    seeds = np.random.SeedSequence([proto.seed, 0xCA1]).generate_state(n)
    name = Path(proto.apu_type).stem
    jobs = [(int(s), str(folder / f"{name}-healthy-{i:02d}.mcap"), proto) for i, s in enumerate(seeds)]
    sys.stderr.write(f"apugw evaluate: {n} healthy cycles of {proto.apu_type} for the calibration\n")
    if n_jobs == 1:
        paths = [_write_healthy_log(j) for j in jobs]
    else:
        with ProcessPoolExecutor(max_workers=n_jobs) as ex:
            paths = list(ex.map(_write_healthy_log, jobs))
    cal = calibrate_type(paths, load_config(), progress=lambda t: sys.stderr.write(f"apugw calibrate: {t}\n"))
    out = folder / f"{name}.toml"
    out.write_text(type_toml(cal))
    sys.stderr.write(f"apugw evaluate: calibrated on {n} cycles -> {out} (held-out false alarms "
                     f"{cal.held_out_alarms} in {cal.held_out_hours:.2f} h)\n")
    return load_config(out)


def unit_histories(results: list[dict], units: int):
    """Each unit's UnitHistory from its history cycles' results: those in which no fault was raised."""
    from gateway.diagnosis.reference import CycleReference, UnitHistory
    hist = {u: UnitHistory(f"unit{u}") for u in range(units)}
    for r in sorted(results, key=lambda r: -r["spec"]["index"]):
        if not r["raised"] and r["reference_record"] is not None:
            hist[r["spec"]["unit"]].cycles.append(CycleReference.from_dict(r["reference_record"]))
    return hist


def _work_on(cfg, proto, job):
    """A cycle as a Dask task: its worker has no initializer, so the configuration and protocol come
    with it (a few kB; the same run_cycle, so the same result as a pool process or this one)."""
    from sim.experiment import run_cycle
    spec, traces, history = job
    return run_cycle(spec, proto, cfg, traces=traces, history=history)


class _DaskCycles:
    """The cycles on the fleet's Dask engine (gateway.fleet.engine: --scheduler, or a LocalCluster of
    --jobs single-threaded workers), as a concurrent.futures executor: submit(_work, job) -> Future."""

    def __init__(self, args, cfg, proto):
        from gateway.fleet.engine import dask_client
        self._ctx = dask_client(workers=args.jobs, scheduler=args.scheduler)
        self._cfg, self._proto = cfg, proto

    def __enter__(self):
        from gateway.fleet.engine import check_workers
        client = self._ctx.__enter__()
        try:
            check_workers(client)                                  # apu-gateway there, this version
            self._ex = client.get_executor(pure=False)
            self._cfg = client.scatter(self._cfg, broadcast=True)  # once to every worker, not per cycle
        except BaseException:
            self._ctx.__exit__(*sys.exc_info())
            raise
        return self

    def submit(self, _fn, job):
        return self._ex.submit(_work_on, self._cfg, self._proto, job)

    def __exit__(self, *exc):
        self._ex.shutdown(wait=False)
        return self._ctx.__exit__(*exc)


def _cycle_executor(args, cfg, proto):
    """Where the cycles run when not in this process: local processes (--executor pool, the default)
    or Dask (--executor dask, or --scheduler ADDRESS)."""
    if args.executor == "dask" or args.scheduler:
        return _DaskCycles(args, cfg, proto)
    return ProcessPoolExecutor(max_workers=args.jobs, initializer=_init, initargs=(cfg, proto))


class EvaluateCommand:
    help = "reproduce the paper's experiment (120 cycles, Tables 1-2, ROC/AUC) through the CAN path, with baselines"
    description = """\
Draws test cycles on the bench ECU (healthy and faulty, faults spread over the fault types,
incipient magnitudes, a fresh unit-to-unit spread per cycle), puts each cycle's DBC-encoded
frames through the gateway's pipeline, and scores the method and the baselines on the same
cycles: confusion matrix, accuracy, sensitivity, specificity, PPV, NPV, ROC/AUC, isolation,
detection delay, false alarms per hour, and Table 1 (RMSE raw vs EKF against truth).

examples:
  apugw evaluate                                  # the default protocol: 120 cycles, 40 faulty
  apugw evaluate --cycles 24 --faulty 12 --seed 7 --out out/eval-small
  apugw evaluate --mismatch 0.03 --drop-rate 0.02 --jitter-ms 3 --json out/robust.json
"""

    def add_arguments(self, parser):
        add_common_arguments(parser)
        parser.add_argument("--cycles", type=int, default=120, help="test cycles (default 120)")
        parser.add_argument("--faulty", type=int, default=40, help="of which faulty (default 40)")
        parser.add_argument("--seed", type=int, default=2026, help="protocol seed (default 2026)")
        parser.add_argument("--beta", type=float, default=0.95, help="posterior threshold (default 0.95)")
        parser.add_argument("--mismatch", type=float, default=0.03, help="unit-to-unit spread, fraction (default 0.03)")
        parser.add_argument("--noise-scale", type=float, default=1.0, help="sensor noise multiplier (default 1)")
        parser.add_argument("--drop-rate", type=float, default=0.0, help="frame loss probability (default 0)")
        parser.add_argument("--jitter-ms", type=float, default=0.0, help="timestamp jitter, ms (default 0)")
        parser.add_argument("--duration", type=float, default=150.0, help="cycle length in s (default 150)")
        parser.add_argument("--via-bus", action="store_true",
                            help="also pass every frame through a python-can virtual bus (slower; same result)")
        parser.add_argument("--units", type=int, default=30,
                            help="APUs the test cycles belong to, each with its healthy history (default 30; "
                                 "0: every cycle a new unit without history)")
        parser.add_argument("--history", type=int, default=3,
                            help="healthy history cycles per unit before its test cycles (default 3)")
        parser.add_argument("--phases", default=",".join(ONSET_PHASES),
                            help=f"onset phases of the faulty cycles (default {','.join(ONSET_PHASES)})")
        parser.add_argument("--apu-type", default="apu131",
                            help="the simulated APU type (sim/types/NAME.toml or a path; default apu131)")
        parser.add_argument("--calibrate", type=int, metavar="N", default=0,
                            help="first calibrate the gateway on N healthy cycles of the type (seeds apart from the "
                                 "test seeds) with `apugw calibrate`, then evaluate with the type file it wrote")
        parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="parallel processes (default: cores)")
        parser.add_argument("--executor", choices=("pool", "dask"), default="pool",
                            help="run the cycles on local processes (pool, default) or on a Dask local cluster of "
                                 "--jobs workers (dask; pip install 'apu-gateway[fleet]')")
        parser.add_argument("--scheduler", metavar="ADDRESS",
                            help="run the cycles on an existing Dask cluster, tcp://HOST:PORT (implies --executor dask)")
        parser.add_argument("--out", default="out/evaluate", help="report folder (default out/evaluate)")
        parser.add_argument("--json", help="also write results.json here")
        parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
        parser.add_argument("--detectability", action="store_true",
                            help="instead of the experiment: the smallest magnitude of each fault type detected in "
                                 ">= 95 %% of cycles, per onset phase, for a new unit and a unit with history "
                                 "(sim/detectability.py; writes detectability.md and .json to --out)")
        parser.add_argument("--detect-levels", default="0.5,1,2", metavar="K,K,...",
                            help="magnitudes as multiples of the low end of each fault's incipient range "
                                 "(default 0.5,1,2)")
        parser.add_argument("--detect-cycles", type=int, default=20, metavar="N",
                            help="cycles per fault, phase and level (one unit each; default 20)")
        parser.add_argument("--detect-faults", default=",".join(FAULTS), metavar="F,F",
                            help="the fault types of the table (default all)")
        parser.add_argument("--detect-history", default="0,10", metavar="H,H",
                            help="healthy history cycles of the units (default 0,10: a new unit and a known one)")

    def run(self, args) -> int:
        from sim.experiment import Protocol, draw_cycles, draw_history
        from sim.plant import load_apu_type

        _db, _dbc, cfg = load_inputs(args)
        for name, v, lo, hi in (("--beta", args.beta, 0.0, 1.0), ("--mismatch", args.mismatch, 0.0, 0.5),
                                ("--noise-scale", args.noise_scale, 0.0, 20.0), ("--drop-rate", args.drop_rate, 0.0, 0.9),
                                ("--jitter-ms", args.jitter_ms, 0.0, 50.0), ("--duration", args.duration, 30.0, 36000.0)):
            if not lo <= v <= hi:
                raise UsageError(f"{name} {v} is outside [{lo}, {hi}]")
        if args.cycles < 1 or args.jobs < 1:
            raise UsageError("--cycles and --jobs must be at least 1")
        phases = tuple(x.strip() for x in args.phases.split(",") if x.strip())
        bad = [x for x in phases if x not in ONSET_PHASES]
        if bad or not phases:
            raise UsageError(f"--phases {args.phases}: use some of {', '.join(ONSET_PHASES)}")
        if args.units < 0 or args.history < 0 or args.calibrate < 0:
            raise UsageError("--units, --history and --calibrate must be >= 0")
        load_apu_type(args.apu_type)                            # a clear error for an unknown type
        proto = Protocol(cycles=args.cycles, faulty=args.faulty, seed=args.seed, beta=args.beta,
                         mismatch=args.mismatch, noise_scale=args.noise_scale, drop_rate=args.drop_rate,
                         jitter_ms=args.jitter_ms, duration_s=args.duration, via_bus=args.via_bus,
                         units=args.units, history=args.history, apu_type=args.apu_type, phases=phases)
        if args.calibrate:
            cfg = calibrate_first(proto, args.calibrate, Path(args.out) / "calibration", args.jobs)
        if args.detectability:
            return run_detectability(args, cfg, proto)
        try:
            specs = draw_cycles(proto)
        except ValueError as exc:
            raise UsageError(str(exc)) from exc
        wall0 = time.perf_counter()
        # traces for the figures: the first healthy cycle (Figure 1) and the first faulty one (Figure 2)
        want = set()
        first_h = next((s.index for s in specs if s.fault is None), None)
        first_f = next((s.index for s in specs if s.fault not in (None, "hung_start")), None)
        if not args.no_figures:
            want |= {i for i in (first_h, first_f) if i is not None}
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        history_results: list[dict] = []
        if proto.units > 0 and proto.history > 0:
            hist_specs = draw_history(proto)
            _run_jobs([(h, False, None) for h in hist_specs], cfg, proto, args, history_results.append,
                      "history")
            sys.stderr.write("\n")
        histories = unit_histories(history_results, proto.units) if proto.units > 0 else {}
        results = []
        jobs = [(s, s.index in want, histories.get(s.unit)) for s in specs]
        jobs.sort(key=lambda j: not j[1])
        onsets = {s.index: None for s in specs}
        trace_figures: list[str] | None = [] if args.no_figures else None
        traces: dict = {}

        def collect(r: dict) -> None:
            results.append(r)
            if r.get("traces"):
                traces[r["spec"]["index"]] = r["traces"]
            onsets[r["spec"]["index"]] = r["labels"].get("onset_s")

        _run_jobs(jobs, cfg, proto, args, collect, "cycles")
        sys.stderr.write("\n")
        results.sort(key=lambda r: r["spec"]["index"])
        report = aggregate(results, proto, cfg, 0.0)
        report["history"] = {"cycles": len(history_results),
                             "kept": sum(len(h.cycles) for h in histories.values()),
                             "false_alarm_cycles": sum(1 for r in history_results if r["raised"])}
        if trace_figures is None:
            trace_figures = write_trace_figures(out, traces, first_h, first_f, onsets, proto.beta)
        figures = trace_figures + ([] if args.no_figures else [write_roc_figure(out, report)])
        # the wall time of everything but writing the report's text: the cycles, the scoring, the figures
        report["wall_s"] = time.perf_counter() - wall0
        report["figures"] = figures
        text = json.dumps(_clean(report), indent=2)
        (out / "results.json").write_text(text + "\n")
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(text + "\n")
        md = render_markdown(report)
        (out / "report.md").write_text(md)
        print(md)
        print(f"apugw evaluate: wrote {out / 'report.md'}, {out / 'results.json'}"
              + (f", {len(figures)} figures" if figures else ""), file=sys.stderr)
        return 0


def _numbers(text: str, name: str, cast=float) -> tuple:
    try:
        vals = tuple(cast(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise UsageError(f"{name} {text}: give numbers separated by commas") from None
    if not vals or min(vals) < 0:
        raise UsageError(f"{name} {text}: give numbers >= 0")
    return vals


def run_detectability(args, cfg, proto) -> int:
    """--detectability: sim.detectability's table on this protocol's type and configuration."""
    from gateway.diagnosis.reference import UnitHistory
    from sim.detectability import DetectProtocol, history_jobs, render, table, cycle_jobs
    if args.detect_cycles < 1:
        raise UsageError("--detect-cycles must be at least 1")
    faults = tuple(x.strip() for x in args.detect_faults.split(",") if x.strip())
    if not faults or any(f not in FAULTS for f in faults):
        raise UsageError(f"--detect-faults {args.detect_faults}: use some of {', '.join(FAULTS)}")
    dp = DetectProtocol(proto, _numbers(args.detect_levels, "--detect-levels"), args.detect_cycles,
                        _numbers(args.detect_history, "--detect-history", int), faults, proto.phases, rate=0.95)
    wall0 = time.perf_counter()
    hist_results: list[dict] = []
    _run_jobs([(h, False, None) for h in history_jobs(dp)], cfg, dp.units_protocol(), args, hist_results.append,
              "history")
    units = unit_histories(hist_results, dp.cycles)
    jobs, keys = [], {}
    for key, spec, h in cycle_jobs(dp):
        past = units[spec.unit].cycles[:h] if h else []
        spec.index = len(jobs)
        keys[spec.index] = key
        jobs.append((spec, False, UnitHistory(f"unit{spec.unit}", list(past)) if past else None))
    outcomes: dict = {}
    _run_jobs(jobs, cfg, dp.units_protocol(), args,
              lambda r: outcomes.setdefault(keys[r["spec"]["index"]], []).append(r["outcomes"]["method"]),
              "cycles")
    sys.stderr.write("\n")
    rows = table(dp, outcomes)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"levels": list(dp.levels), "cycles": dp.cycles, "histories": list(dp.histories), "rate": dp.rate,
            "beta": proto.beta, "duration_s": proto.duration_s, "apu_type": proto.apu_type, "seed": proto.seed,
            "history_cycles_kept": {u: len(h.cycles) for u, h in units.items()},
            "wall_s": time.perf_counter() - wall0}
    (out / "detectability.json").write_text(json.dumps(_clean({"protocol": meta, "rows": rows}), indent=2) + "\n")
    md = "\n".join(["# Detectability", "", *render(rows, dp.rate), ""])
    (out / "detectability.md").write_text(md)
    print(md)
    return 0


def _progress(done: int, total: int, wall0: float, label: str = "cycles") -> None:
    el = time.perf_counter() - wall0
    bar = "#" * int(30 * done / total)
    sys.stderr.write(f"\r  {label:8s} [{bar:30s}] {done}/{total}  {el:5.1f} s")
    sys.stderr.flush()


def _clean(o):
    if isinstance(o, float):
        return None if math.isnan(o) or math.isinf(o) else o
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    return o


def aggregate(results: list[dict], proto, cfg, wall: float) -> dict:
    labels = list(FAULTS) + ["unknown"]
    methods = list(results[0]["outcomes"].keys()) if results else ["method"]
    per = {}
    for m in methods:
        outcomes = [CycleOutcome(**r["outcomes"][m]) for r in results]
        per[m] = summarise(outcomes, proto.beta if m == "method" else None, labels)
    rmse = {}
    # Table 1 is the accuracy of the estimate against truth on healthy cycles: on a faulty cycle a
    # sensor fault makes the "raw" error the injected bias, which is not measurement noise
    healthy = [r for r in results if not r["spec"]["fault"]] or results
    for n in ("rotor_speed", "egt", "oil_pressure"):
        sse = sum(r["rmse"][n]["sse"] for r in healthy)
        sse_e = sum(r["rmse"][n]["sse_ekf"] for r in healthy)
        cnt = sum(r["rmse"][n]["n"] for r in healthy)
        raw = math.sqrt(sse / cnt) if cnt else float("nan")
        ekf = math.sqrt(sse_e / cnt) if cnt else float("nan")
        rmse[n] = {"raw": raw, "ekf": ekf, "reduction_pct": 100 * (1 - ekf / raw) if raw else float("nan"),
                   "samples": cnt, "cycles": len(healthy)}
    main = per.pop("method")
    keys = ("accuracy", "sensitivity", "specificity", "ppv", "npv", "auc", "isolation_accuracy", "confusion",
            "detection_delay_s", "code_delay_s", "false_alarms_per_hour", "roc_paper_range", "isolation_confusion",
            "roc")
    report = {k: main[k] for k in keys}
    report["rmse"] = rmse
    phases = list(getattr(proto, "phases", ())) or sorted({r["spec"].get("phase") for r in results} - {None})
    groups = {ph: [CycleOutcome(**r["outcomes"]["method"]) for r in results
                   if r["spec"]["fault"] and r["spec"].get("phase") == ph] for ph in phases}
    report["by_onset_phase"] = by_group(groups, proto.beta, labels)
    report["baselines"] = {m: {k: v[k] for k in keys} for m, v in per.items()}
    for m, v in report["baselines"].items():
        v["by_onset_phase"] = by_group({ph: [CycleOutcome(**r["outcomes"][m]) for r in results
                                             if r["spec"]["fault"] and r["spec"].get("phase") == ph]
                                        for ph in phases}, None, labels)
    report["frames"] = {"decoded": sum(r["frames"]["decoded"] for r in results),
                        "errors": sum(r["frames"]["errors"] for r in results),
                        "sent": sum(r["frames"]["sent"] for r in results)}
    report["protocol"] = dict(asdict(proto), fault_types=list(FAULTS),
                              faulty_per_type={f: sum(1 for r in results if r["spec"]["fault"] == f) for f in FAULTS})
    report["fault_ranges"] = _fault_ranges(results)
    report["cycles"] = [{"index": r["spec"]["index"], "seed": r["spec"]["seed"], "fault": r["spec"]["fault"] or "healthy",
                         "unit": r["spec"].get("unit"), "phase": r["spec"].get("phase"),
                         "onset_s": r["labels"].get("onset_s"), "magnitude": r["labels"].get("magnitude"),
                         "score": r["outcomes"]["method"]["score"],
                         "detected_t": r["outcomes"]["method"]["detected_t"],
                         "coded_t": r["outcomes"]["method"].get("coded_t"),
                         "isolated": r["outcomes"]["method"]["isolated"]} for r in results]
    report["config"] = strip_ranges(cfg)
    report["wall_s"] = wall
    return report


def _fault_ranges(results):
    ranges = {}
    for r in results:
        f = r["spec"]["fault"]
        if not f:
            continue
        mag = r["labels"].get("magnitude")
        if mag is None:
            continue
        lo, hi = ranges.get(f, (mag, mag))
        ranges[f] = (min(lo, mag), max(hi, mag))
    return {f: {"min": lo, "max": hi} for f, (lo, hi) in ranges.items()}


def write_trace_figures(out: Path, traces: dict, first_h, first_f, onsets: dict, beta: float) -> list[str]:
    """Figure 1 (rotor speed over the first healthy cycle's start) and Figure 2 (posteriors around
    the first faulty cycle's onset), from those cycles' traces."""
    from gateway.report import figures as fig
    written = []
    if first_h is not None and traces.get(first_h):
        tr = traces[first_h]
        p = out / "figure1_rotor_speed_start.png"
        fig.plot_start(tr["measurement"], tr["estimate"], tr["truth"], p)
        written.append(str(p))
    if first_f is not None and traces.get(first_f):
        tr = traces[first_f]
        p = out / "figure2_posterior.png"
        fig.plot_posteriors(tr["posterior"], beta, onsets.get(first_f), p)
        written.append(str(p))
    return written


def write_roc_figure(out: Path, report: dict) -> str:
    """Figure 3: the ROC curves of the method and the baselines."""
    from gateway.report import figures as fig
    curves = {"method (EKF + HMM Bayes)": (report["roc"]["fpr"], report["roc"]["tpr"], report["auc"])}
    for name, b in report["baselines"].items():
        curves[name] = (b["roc"]["fpr"], b["roc"]["tpr"], b["auc"])
    p = out / "figure3_roc.png"
    fig.plot_roc(curves, p)
    return str(p)


def _pct(x):
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.2f} %"


def render_markdown(r: dict) -> str:
    p = r["protocol"]
    L = []
    L.append("# apu-gateway evaluation\n")
    L.append(f"Protocol: {p['cycles']} cycles ({p['faulty']} faulty, {p['cycles'] - p['faulty']} healthy) of "
             f"{p['duration_s']:.0f} s, seed {p['seed']}, beta {p['beta']}, unit-to-unit spread {p['mismatch']}, "
             f"noise scale {p['noise_scale']}, frame loss {p['drop_rate']}, jitter {p['jitter_ms']} ms"
             f"{', frames through a python-can virtual bus' if p.get('via_bus') else ''}; APU type {p.get('apu_type')}, "
             f"{p.get('units')} units with {p.get('history')} healthy history cycles each "
             f"({r.get('history', {}).get('kept', 0)} kept; 0 units: a new unit per cycle). "
             f"Faulty cycles per type: " + ", ".join(f"{k} {v}" for k, v in p["faulty_per_type"].items()) + ".")
    L.append(f"Every cycle's frames were DBC-encoded by the bench ECU and decoded by the gateway: "
             f"{r['frames']['decoded']:,} frames decoded, {r['frames']['errors']:,} frame errors "
             f"(of {r['frames']['sent']:,} sent). Wall time {r['wall_s']:.1f} s.\n")
    if r.get("fault_ranges"):
        L.append("Fault magnitudes drawn: " + "; ".join(f"{k} {v['min']:.3g}..{v['max']:.3g}"
                                                      for k, v in r["fault_ranges"].items()) + ".\n")
    L.append("## Table 1: RMSE against truth, raw measurement vs EKF\n")
    first = next(iter(r["rmse"].values()), {})
    L.append(f"Over the {first.get('cycles', '?')} healthy cycles, every measurement vector "
             f"({first.get('samples', 0):,} per parameter), truth interpolated at the vector's time.\n")
    L.append("| parameter | raw | EKF | reduction | paper raw | paper EKF | paper reduction |")
    L.append("|---|---|---|---|---|---|---|")
    for n, v in r["rmse"].items():
        pr = PAPER["rmse"][n]
        L.append(f"| {n} ({UNITS[n]}) | {v['raw']:.2f} | {v['ekf']:.2f} | {v['reduction_pct']:.1f} % | "
                 f"{pr[0]} | {pr[1]} | {pr[2]} % |")
    L.append("\n## Table 2: detection over the cycles\n")
    L.append("| method | TP | FP | FN | TN | accuracy | sensitivity | specificity | PPV | NPV | AUC | isolation | "
             "delay median / p95 (s) | false alarms / h |")
    L.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")

    def row(name, m):
        cc = m["confusion"]
        d = m["detection_delay_s"]
        dm = "n/a" if d["median"] is None or (isinstance(d["median"], float) and math.isnan(d["median"])) \
            else f"{d['median']:.2f} / {d['p95']:.2f}"
        fa = m["false_alarms_per_hour"]
        fa_s = "n/a" if fa is None or (isinstance(fa, float) and math.isnan(fa)) else f"{fa:.2f}"
        return (f"| {name} | {cc['tp']} | {cc['fp']} | {cc['fn']} | {cc['tn']} | {_pct(m['accuracy'])} | "
                f"{_pct(m['sensitivity'])} | {_pct(m['specificity'])} | {_pct(m['ppv'])} | {_pct(m['npv'])} | "
                f"{m['auc']:.3f} | {_pct(m['isolation_accuracy'])} | {dm} | {fa_s} |")

    L.append(row("**EKF + HMM Bayes (this gateway)**", r))
    for name, m in r["baselines"].items():
        L.append(row(name, m))
    pc = PAPER["confusion"]
    L.append(f"| paper (EKF + eq. 10) | {pc['tp']} | {pc['fp']} | {pc['fn']} | {pc['tn']} | 95.83 % | 95.00 % | "
             f"96.25 % | 92.70 % | 97.50 % | 0.956 | n/a | n/a | n/a |")
    if r.get("by_onset_phase"):
        L.append("\n## Detection by onset phase (faulty cycles)\n")
        L.append("Onset phases: poweron = already there when the APU is started; start = begun in the start; "
                 "run = in running and load steps; cooldown = in the cool-down.\n")
        L.append("Isolation is the fault of the first code the gateway raised after the onset (the score's "
                 "crossing names it when no code was raised); delay: to the crossing, and to that code.\n")
        L.append("| method | " + " | ".join(f"{ph}: cycles / sensitivity / isolation / delay, code (s)"
                                            for ph in r["by_onset_phase"]) + " |")
        L.append("|---|" + "---|" * len(r["by_onset_phase"]))

        def prow(name, bp):
            cells = []
            for ph in r["by_onset_phase"]:
                v = bp.get(ph)
                if not v:
                    cells.append("n/a")
                    continue
                dm_s = ", ".join("n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.1f}"
                                 for x in (v["detection_delay_s_median"], v.get("code_delay_s_median")))
                cells.append(f"{v['cycles']} / {_pct(v['sensitivity'])} / {_pct(v['isolation_accuracy'])} / {dm_s}")
            return f"| {name} | " + " | ".join(cells) + " |"

        L.append(prow("**this gateway**", r["by_onset_phase"]))
        for name, m in r["baselines"].items():
            L.append(prow(name, m.get("by_onset_phase", {})))
    L.append("\n## ROC over the paper's beta range (this gateway)\n")
    L.append("| beta | TPR | FPR |")
    L.append("|---|---|---|")
    for pt in r["roc_paper_range"]:
        L.append(f"| {pt['beta']:.2f} | {_pct(pt['tpr'])} | {_pct(pt['fpr'])} |")
    L.append("\n## Isolation: injected fault (rows) vs fault named at detection (columns)\n")
    m = r["isolation_confusion"]
    cols = list(next(iter(m.values())).keys()) if m else []
    L.append("| injected | " + " | ".join(cols) + " |")
    L.append("|---|" + "---|" * len(cols))
    for k, v in m.items():
        L.append(f"| {k} | " + " | ".join(str(v.get(c, 0)) for c in cols) + " |")
    if r.get("figures"):
        L.append("\n## Figures\n")
        for f in r["figures"]:
            L.append(f"- ![{Path(f).stem}]({Path(f).name})")
    L.append("")
    return "\n".join(L)
