"""Fleet throughput: `apugw fleet` on a Dask LocalCluster of 1 and of 2 workers, beside the serial
`apugw replay --unit` loop over the same logs, in the same run.

    python bench/run.py --only fleet [--quick]

The logs: simulated 60-s cycles (bench ECU, .mcap) of three units, written once to a temporary folder.
Figures (logs/s = logs replayed, trended and written to a fresh trend store and fault history per second):

- serial_replay_logs_per_s: `apugw replay LOG --unit SN --store S --history H` run in this process, log after log
  (the command's own work; no interpreter start per log).
- fleet_logs_per_s_1w / _2w: run_fleet on a LocalCluster of 1 / 2 single-threaded worker processes,
  from the first submit to the last row written; the cluster is started and its workers have
  imported the gateway before the clock starts (a fleet run of thousands of logs pays that once).
  fleet_cluster_start_s is that start, measured apart.
- fleet_scaling_2w: fleet_logs_per_s_2w / fleet_logs_per_s_1w, beside the ideal (the core count, at
  most 2). Others' work on a shared machine takes cores too: read it beside the 1-worker figure.
- fleet_cpu_s_per_log: a task's CPU time in its worker (mean over both runs), beside serial_cpu_s_per_log,
  this process's CPU time per log of the serial loop: the cost of a log, whatever the machine's load.
- fleet_worker_peak_rss_mb: the largest peak resident memory a worker process reported after its
  tasks, beside fleet_worker_idle_rss_mb, the same before its first task (distributed's own share).
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.figure import Figure  # noqa: E402 (after the path is set)


def _make_logs(root: Path, n: int) -> list[Path]:
    from gateway.cli import main
    units = ("SN101", "SN102", "SN103")
    paths = []
    for i in range(n):
        p = root / units[i % len(units)] / f"cycle_{i // len(units):03d}.mcap"
        with contextlib.redirect_stderr(io.StringIO()):
            assert main(["sim", "--duration", "60", "--seed", str(100 + i), "-o", str(p)]) == 0
        paths.append(p)
    return sorted(paths)


def _serial(logs: list[Path], store: Path, history: Path) -> tuple[float, float]:
    """(wall s, CPU s of this process)."""
    from gateway.cli import main
    t0, c0 = time.perf_counter(), time.process_time()
    for p in logs:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            assert main(["replay", str(p), "--unit", p.parent.name, "--store", str(store),
                         "--history", str(history)]) == 0
    return time.perf_counter() - t0, time.process_time() - c0


def _fleet(logs: list[Path], store: Path, history: Path, workers: int) -> tuple:
    """(cluster start s, run s, worker peak RSS MB before any task, and after all, CPU s of the tasks)."""
    from gateway.contract import default_dbc_path
    from gateway.faults import FaultCatalogue
    from gateway.fleet.client import make_tasks, run_fleet
    from gateway.fleet.history import FleetFaultHistory
    from gateway.fleet.engine import dask_client
    from gateway.fleet.task import _max_rss_mb, load_worker_inputs
    from gateway.trend.store import TrendStore
    dbc = str(default_dbc_path())
    tasks = make_tasks(logs, "dir")
    t0 = time.perf_counter()
    order = tuple(e.name for e in FaultCatalogue.default())
    with dask_client(workers=workers) as client, TrendStore(store) as st, FleetFaultHistory(history, order) as fh:
        client.wait_for_workers(workers)
        idle = max(client.run(_max_rss_mb).values())
        client.run(lambda: bool(load_worker_inputs(None, dbc)))       # the imports and the DBC, once
        t1 = time.perf_counter()
        run = run_fleet(client, tasks, st, dbc_path=dbc, fault_history=fh)
        t2 = time.perf_counter()
    assert not run.failures, [r.failure for r in run.failures]
    return (t1 - t0, t2 - t1, idle, max(r.worker_max_rss_mb for r in run.results),
            sum(r.cpu_s for r in run.results))


def run(quick: bool = False) -> list[Figure]:
    n = 4 if quick else 12
    with tempfile.TemporaryDirectory(prefix="apugw-bench-fleet-") as tmp:
        root = Path(tmp)
        logs = _make_logs(root / "logs", n)
        load = os.getloadavg()[0]
        serial_s, serial_cpu = _serial(logs, root / "serial.sqlite", root / "serial-faults.sqlite")
        start1, run1, idle1, rss1, cpu1 = _fleet(logs, root / "fleet1.sqlite", root / "faults1.sqlite", 1)
        start2, run2, idle2, rss2, cpu2 = _fleet(logs, root / "fleet2.sqlite", root / "faults2.sqlite", 2)
        load = max(load, os.getloadavg()[0])
    serial = n / serial_s
    w1, w2 = n / run1, n / run2
    cores = min(2, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
    note = f"{n} logs of 60 s, 3 units, load avg up to {load:.1f}"
    return [
        Figure("serial_replay_logs_per_s", serial, None, None, note + ", apugw replay --unit in-process"),
        Figure("fleet_logs_per_s_1w", w1, "serial_replay_logs_per_s", serial, note + ", LocalCluster 1 worker"),
        Figure("fleet_logs_per_s_2w", w2, "fleet_logs_per_s_1w", w1, note + ", LocalCluster 2 workers"),
        Figure("fleet_scaling_2w", w2 / w1, "fleet_scaling_ideal", float(cores), "2 workers over 1"),
        Figure("fleet_cpu_s_per_log", (cpu1 + cpu2) / (2 * n), "serial_cpu_s_per_log", serial_cpu / n,
               "a task's CPU time in its worker, beside apugw replay's in this process"),
        Figure("fleet_cluster_start_s", max(start1, start2), None, None,
               f"LocalCluster start + worker imports (1 w {start1:.1f} s, 2 w {start2:.1f} s)"),
        Figure("fleet_worker_peak_rss_mb", max(rss1, rss2), "fleet_worker_idle_rss_mb", max(idle1, idle2),
               "worker peak RSS after the tasks, beside before the first"),
    ]
