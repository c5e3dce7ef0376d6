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
from gateway.evaluation.metrics import CycleOutcome, summarise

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


def _work(spec_and_traces):
    from sim.experiment import run_cycle
    spec, traces = spec_and_traces
    return run_cycle(spec, _PROTO, _CFG, traces=traces)


def _work_on(cfg, proto, spec_and_traces):
    """A cycle as a Dask task: its worker has no initializer, so the configuration and protocol come
    with it (a few kB; the same run_cycle, so the same result as a pool process or this one)."""
    from sim.experiment import run_cycle
    spec, traces = spec_and_traces
    return run_cycle(spec, proto, cfg, traces=traces)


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
        parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="parallel processes (default: cores)")
        parser.add_argument("--executor", choices=("pool", "dask"), default="pool",
                            help="run the cycles on local processes (pool, default) or on a Dask local cluster of "
                                 "--jobs workers (dask; pip install 'apu-gateway[fleet]')")
        parser.add_argument("--scheduler", metavar="ADDRESS",
                            help="run the cycles on an existing Dask cluster, tcp://HOST:PORT (implies --executor dask)")
        parser.add_argument("--out", default="out/evaluate", help="report folder (default out/evaluate)")
        parser.add_argument("--json", help="also write results.json here")
        parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")

    def run(self, args) -> int:
        from sim.experiment import Protocol, draw_cycles

        _db, _dbc, cfg = load_inputs(args)
        for name, v, lo, hi in (("--beta", args.beta, 0.0, 1.0), ("--mismatch", args.mismatch, 0.0, 0.5),
                                ("--noise-scale", args.noise_scale, 0.0, 20.0), ("--drop-rate", args.drop_rate, 0.0, 0.9),
                                ("--jitter-ms", args.jitter_ms, 0.0, 50.0), ("--duration", args.duration, 30.0, 36000.0)):
            if not lo <= v <= hi:
                raise UsageError(f"{name} {v} is outside [{lo}, {hi}]")
        if args.cycles < 1 or args.jobs < 1:
            raise UsageError("--cycles and --jobs must be at least 1")
        proto = Protocol(cycles=args.cycles, faulty=args.faulty, seed=args.seed, beta=args.beta,
                         mismatch=args.mismatch, noise_scale=args.noise_scale, drop_rate=args.drop_rate,
                         jitter_ms=args.jitter_ms, duration_s=args.duration, via_bus=args.via_bus)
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
        results = []
        jobs = [(s, s.index in want) for s in specs]
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        onsets = {s.index: None for s in specs}
        trace_figures: list[str] | None = None if not args.no_figures else []
        traces: dict = {}

        def collect(r: dict) -> None:
            results.append(r)
            if r.get("traces"):
                traces[r["spec"]["index"]] = r["traces"]
            onsets[r["spec"]["index"]] = r["labels"].get("onset_s")

        if args.jobs == 1 and args.executor == "pool" and not args.scheduler:
            _use(cfg, proto)
            old = _cycles_gc()
            try:
                for k, j in enumerate(jobs):
                    collect(_work(j))
                    _progress(k + 1, len(jobs), wall0)
            finally:                       # this process goes on (a test, a notebook): as it was
                gc.unfreeze()
                gc.set_threshold(*old)
        else:
            # the trace cycles first, so that Figures 1 and 2 (matplotlib's import and two plots,
            # about a second) are drawn by this process while the last cycles still run on fewer
            # workers than cores, instead of after them
            jobs.sort(key=lambda j: not j[1])
            with _cycle_executor(args, cfg, proto) as ex:
                futs = [ex.submit(_work, j) for j in jobs]
                for k, f in enumerate(as_completed(futs)):
                    collect(f.result())
                    _progress(k + 1, len(jobs), wall0)
                    running = len(futs) - (k + 1)
                    if trace_figures is None and running < args.jobs and len(traces) == len(want):
                        trace_figures = write_trace_figures(out, traces, first_h, first_f, onsets, proto.beta)
        sys.stderr.write("\n")
        results.sort(key=lambda r: r["spec"]["index"])
        report = aggregate(results, proto, cfg, 0.0)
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


def _progress(done: int, total: int, wall0: float) -> None:
    el = time.perf_counter() - wall0
    bar = "#" * int(30 * done / total)
    sys.stderr.write(f"\r  cycles [{bar:30s}] {done}/{total}  {el:5.1f} s")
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
            "detection_delay_s", "false_alarms_per_hour", "roc_paper_range", "isolation_confusion", "roc")
    report = {k: main[k] for k in keys}
    report["rmse"] = rmse
    report["baselines"] = {m: {k: v[k] for k in keys} for m, v in per.items()}
    report["frames"] = {"decoded": sum(r["frames"]["decoded"] for r in results),
                        "errors": sum(r["frames"]["errors"] for r in results),
                        "sent": sum(r["frames"]["sent"] for r in results)}
    report["protocol"] = dict(asdict(proto), fault_types=list(FAULTS),
                              faulty_per_type={f: sum(1 for r in results if r["spec"]["fault"] == f) for f in FAULTS})
    report["fault_ranges"] = _fault_ranges(results)
    report["cycles"] = [{"index": r["spec"]["index"], "seed": r["spec"]["seed"], "fault": r["spec"]["fault"] or "healthy",
                         "onset_s": r["labels"].get("onset_s"), "magnitude": r["labels"].get("magnitude"),
                         "score": r["outcomes"]["method"]["score"],
                         "detected_t": r["outcomes"]["method"]["detected_t"],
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
             f"{', frames through a python-can virtual bus' if p.get('via_bus') else ''}. "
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
