"""`apugw fleet`: replay and trend many recorded cycles of many units on a Dask cluster."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from gateway.commands.common import add_common_arguments, load_inputs
from gateway.errors import UsageError
from gateway.maintenance.history import DEFAULT_HISTORY
from gateway.trend.store import DEFAULT_STORE


class _Progress:
    """A progress bar (tqdm) on a terminal; otherwise a plain line every `every` logs and at the end."""

    def __init__(self, total: int, every: int | None, stream=None):
        stream = sys.stderr if stream is None else stream      # at call time: sys.stderr may have been replaced
        self.total, self.done, self.failed, self.stream = total, 0, 0, stream
        self.every = every or max(1, total // 10)
        self.t0 = time.perf_counter()
        self.bar = None
        if stream.isatty():
            try:
                from tqdm import tqdm
                self.bar = tqdm(total=total, unit="log", file=stream, desc="fleet", dynamic_ncols=True)
            except ImportError:
                pass

    def __call__(self, res) -> None:
        self.done += 1
        self.failed += 0 if res.ok else 1
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(failed=self.failed, refresh=False)
        elif self.done % self.every == 0 or self.done == self.total:
            el = time.perf_counter() - self.t0
            print(f"apugw fleet: {self.done}/{self.total} logs, {self.failed} failed, {el:.1f} s", file=self.stream,
                  flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class FleetCommand:
    help = "replay and trend many units' recorded cycles on a Dask cluster (local, or tcp://HOST:PORT)"
    description = """\
Replays every log through the gateway's pipeline, one Dask task per log (decode, diagnose, trend
record, fault events), and writes the trend records to the trend store and the fault events, codes,
freeze frames and cycle summaries to the fault history, in cycle order per unit (the logs' path
order, numbers compared as numbers), as `apugw replay --unit` of each log in that order would; a log
already in the history is not counted again. The unit is the log's folder name (logs/SN42/*.mcap,
--unit-from dir) or the `unit` of its apugw metadata (--unit-from meta). Without --workers or
--scheduler: a local cluster with one single-threaded worker process per core. A log that cannot be
used is reported with the reason and the others go on; exit 1 if any failed, 2 on bad usage.

Prints the fleet table: per unit, cycles in the store, faults active at the end of its newest cycle
and previously active (the fault history's, of every cycle it holds), the worst margin to a limit and the forecast cycles to it, worst first.

examples:
  apugw fleet logs/ --store logs/trend.sqlite
  apugw fleet logs/SN42 logs/SN43 --workers 2 --png out/fleet.png
  apugw fleet /shared/logs --scheduler tcp://10.0.0.5:8786 --json > fleet.json
"""

    def add_arguments(self, parser):
        parser.add_argument("logs", nargs="+", metavar="LOG_OR_DIR", help="logs, or folders searched for *.mcap")
        add_common_arguments(parser)
        parser.add_argument("--store", default=str(DEFAULT_STORE), metavar="FILE",
                            help=f"trend store (default {DEFAULT_STORE})")
        parser.add_argument("--history", default=str(DEFAULT_HISTORY), metavar="FILE",
                            help=f"fault history (default {DEFAULT_HISTORY}; see `apugw faults history`)")
        g = parser.add_mutually_exclusive_group()
        g.add_argument("--workers", type=int, metavar="N", help="local cluster of N worker processes (default: cores)")
        g.add_argument("--scheduler", metavar="ADDRESS", help="an existing cluster's scheduler, tcp://HOST:PORT")
        parser.add_argument("--unit-from", choices=("dir", "meta"), default="dir",
                            help="the unit is the log's folder name (dir, default) or its metadata's unit (meta)")
        parser.add_argument("--json", action="store_true", help="print the fleet table and failures as JSON")
        parser.add_argument("--png", metavar="FILE", help="write a fleet overview figure")
        parser.add_argument("--progress-every", type=int, metavar="N",
                            help="without a terminal: a progress line every N logs (default: a tenth of them)")

    def run(self, args) -> int:
        from gateway.faults import FaultCatalogue
        from gateway.fleet.client import find_logs, make_tasks, run_fleet
        from gateway.fleet.history import FleetFaultHistory
        from gateway.fleet.engine import check_scheduler_address, check_workers, dask_client, require_dask
        from gateway.trend.store import TrendStore
        _db, dbc_path, cfg = load_inputs(args, forecast=True, limits_required=True)  # bad DBC or config: said now, before any cluster
        require_dask()
        if args.workers is not None and args.workers < 1:
            raise UsageError(f"--workers {args.workers}: must be at least 1")
        if args.progress_every is not None and args.progress_every < 1:
            raise UsageError(f"--progress-every {args.progress_every}: must be at least 1")
        if args.scheduler:
            check_scheduler_address(args.scheduler)
        tasks = make_tasks(find_logs(args.logs), args.unit_from)
        config_path = str(Path(args.config).resolve()) if args.config else None
        dbc = str(Path(dbc_path).resolve())
        wall0 = time.perf_counter()
        order = tuple(e.name for e in FaultCatalogue.default())
        with TrendStore(args.store) as store, FleetFaultHistory(args.history, order) as faults, \
                dask_client(args.workers, args.scheduler) as client:
            n_workers = check_workers(client)
            print(f"apugw fleet: {len(tasks)} logs on {n_workers} worker(s) "
                  f"({args.scheduler or 'local cluster'})", file=sys.stderr)
            progress = _Progress(len(tasks), args.progress_every)
            try:
                run = run_fleet(client, tasks, store, config_path=config_path, dbc_path=dbc, fault_history=faults,
                                on_result=progress)
            finally:
                progress.close()
            wall = time.perf_counter() - wall0
            rows = self._table(cfg, run, store, faults)
        return self._report(args, run, rows, wall, n_workers)

    @staticmethod
    def _table(cfg, run, store, faults):
        from gateway.fleet.table import fleet_table
        units = sorted({r.unit for r in run.results if r.unit is not None})
        return fleet_table(cfg, run.results, {u: store.records(u, "run") for u in units},
                           {u: faults.faults_of(u) for u in units})

    @staticmethod
    def _report(args, run, rows, wall: float, n_workers: int) -> int:
        from gateway.fleet.table import render_table
        fails = run.failures
        for r in fails:
            print(f"apugw fleet: FAILED {r.path}: {r.failure}", file=sys.stderr)
        ok = [r for r in run.results if r.ok]
        rss = max((r.worker_max_rss_mb for r in ok), default=0.0)
        if args.json:
            out = {"logs": len(run.results), "ok": len(ok), "failed": [{"path": r.path, "reason": r.failure}
                                                                        for r in fails],
                   "new_records": run.new_records, "workers": n_workers, "wall_s": wall,
                   "units": [r.as_dict() for r in rows]}
            print(json.dumps(out, indent=2, allow_nan=False))
        else:
            print(render_table(rows))
        if args.png:
            from gateway.fleet.plot import plot_fleet
            print(f"apugw fleet: figure -> {plot_fleet(rows, args.png)}", file=sys.stderr)
        rate = len(run.results) / wall if wall > 0 else 0.0
        print(f"apugw fleet: {len(run.results)} logs, {len(ok)} replayed, {len(fails)} failed"
              + (f" ({', '.join(Path(r.path).name for r in fails)})" if fails else "")
              + f"; {sum(run.new_records.values())} new trend records in {args.store}; {wall:.1f} s, "
              f"{rate:.2f} logs/s on {n_workers} worker(s); worker peak memory {rss:.0f} MB", file=sys.stderr)
        return 1 if fails else 0
