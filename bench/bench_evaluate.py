"""The paper's experiment, end to end: evaluate_wall_s for the default protocol (120 cycles, 2 cores).

The run is `apugw evaluate` as the issue describes it, with everything it does by default: the
cycles, the scoring, the three PNG figures (about 1.5 s of matplotlib, partly overlapped with the
last cycles) and the report files.

Beside it, evaluate_sim_only_s: the bench ECU producing the same cycles' frames with no gateway
(the part of the wall time that is the simulator's), in the same run. --quick runs 12 cycles and
scales nothing: the figure is then named evaluate_wall_s_12_cycles.

evaluate_cpu_per_cycle_s: the worker processes' CPU time (user + system) per cycle, the figure the
wall time is made of and less moved by a busy machine; beside it the same for the simulator alone.
"""

from __future__ import annotations

import contextlib
import os
import resource
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


from bench.figure import Figure  # noqa: E402 (after the path is set)


def _sim_only(spec_proto):
    from sim.experiment import cycle_scenario
    from sim.scenario import ScenarioRun
    spec, p = spec_proto
    sc = cycle_scenario(spec, p)
    n = 0
    for kind, _item in ScenarioRun(sc):
        n += kind == "frame"
    return n


def run(quick: bool = False) -> list:
    from gateway.cli import main
    from sim.experiment import Protocol, draw_cycles, draw_history
    cycles, faulty = (12, 6) if quick else (120, 40)
    jobs = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as d:
        c0 = _children_cpu()
        t0 = time.perf_counter()
        with open(os.devnull, "w") as null, contextlib.redirect_stdout(null), contextlib.redirect_stderr(null):
            rc = main(["evaluate", "--cycles", str(cycles), "--faulty", str(faulty), "--jobs", str(jobs),
                       "--out", d])
        wall = time.perf_counter() - t0
        cpu = _children_cpu() - c0
    if rc != 0:
        raise RuntimeError(f"apugw evaluate exited {rc}")
    p = Protocol(cycles=cycles, faulty=faulty)
    specs = draw_history(p) + draw_cycles(p)      # the units' healthy history cycles run first, as evaluate does
    c0 = _children_cpu()
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=jobs) as ex:
        frames = sum(ex.map(_sim_only, [(s, p) for s in specs]))
    sim_wall = time.perf_counter() - t0
    sim_cpu = _children_cpu() - c0
    name = "evaluate_wall_s" if not quick else f"evaluate_wall_s_{cycles}_cycles"
    return [Figure(name, wall, "evaluate_sim_only_s" if not quick else f"evaluate_sim_only_s_{cycles}_cycles",
                   sim_wall, f"{cycles} test cycles + {len(specs) - cycles} history cycles, {frames:,} frames, {jobs} processes"),
            Figure("evaluate_cpu_per_cycle_s", cpu / len(specs), "evaluate_sim_only_cpu_per_cycle_s", sim_cpu / len(specs),
                   "worker processes' user + system CPU per 150-s cycle")]


def _children_cpu() -> float:
    """User + system CPU seconds of this process's finished (waited-for) children so far."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime
