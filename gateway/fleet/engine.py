"""The Dask engine: a client on a LocalCluster (one single-threaded worker process per core) or on an
existing cluster (`dask scheduler` + `dask worker` processes), used by `apugw fleet` and `apugw evaluate`.

    with dask_client(workers=2) as client: ...                 # LocalCluster on 127.0.0.1, random ports
    with dask_client(scheduler="tcp://10.0.0.5:8786") as client: ...

Single-threaded workers: a task is pure Python (the pipeline holds the GIL), so a second thread in a
worker would only share its core; processes scale. The local cluster listens on 127.0.0.1 only, on
ephemeral ports, without the dashboard (nothing else on the machine is bound or exposed).

The workers are started with multiprocessing's spawn: a script that opens a local cluster must do it
under `if __name__ == "__main__":` (the `apugw` console script does).
"""

from __future__ import annotations

import os
import re
from contextlib import contextmanager

from gateway.errors import UsageError

# distributed samples every thread's stack every 10 ms for its dashboard's profile: measured on a 60-s
# log's task, 1.34 CPU-s with it and 1.17 without (1.03 in a plain process; 6 tasks each, 2 runs,
# bench machine). Nothing here reads the profile. On an existing cluster, set it in the workers'
# environment: DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False
WORKER_CONFIG = {"distributed.worker.profile.enabled": False}

_ADDRESS = re.compile(r"^(tcp|tls)://[^\s:/]+:\d{1,5}$")


def require_dask():
    """The distributed package, or a UsageError telling how to install it."""
    try:
        import distributed
    except ImportError:
        raise UsageError("the fleet engine needs dask and distributed: pip install 'apu-gateway[fleet]'") from None
    return distributed


def check_scheduler_address(address: str) -> str:
    a = (address or "").strip()
    if not _ADDRESS.match(a):
        raise UsageError(f"--scheduler {address!r}: give the scheduler's address as tcp://HOST:PORT "
                         "(what `dask scheduler` prints, e.g. tcp://10.0.0.5:8786)")
    return a


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


@contextmanager
def dask_client(workers: int | None = None, scheduler: str | None = None, connect_timeout_s: float = 10.0):
    """A distributed.Client on `scheduler`, or on a LocalCluster of `workers` (default: one per core)."""
    distributed = require_dask()
    if scheduler is not None:
        address = check_scheduler_address(scheduler)
        try:
            client = distributed.Client(address, timeout=connect_timeout_s)
        except (OSError, TimeoutError) as exc:
            raise UsageError(f"--scheduler {address}: no Dask scheduler answers there "
                             f"within {connect_timeout_s:g} s ({exc})") from None
        try:
            yield client
        finally:
            client.close()
        return
    n = default_workers() if workers is None else int(workers)
    if n < 1:
        raise UsageError(f"--workers {n}: must be at least 1")
    import dask
    # no dashboard; the scheduler's HTTP server (health routes) on an ephemeral port, not its default 8787;
    # the workers (their nannies pass them this configuration) without the statistical profiler
    with dask.config.set(WORKER_CONFIG):
        cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                           scheduler_port=0, dashboard_address=None, silence_logs=40,
                                           scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"})
    try:
        client = distributed.Client(cluster)
        try:
            yield client
        finally:
            client.close()
    finally:
        cluster.close()


def worker_count(client) -> int:
    return len(client.scheduler_info().get("workers", {}))


def _gateway_version() -> str:
    from gateway import __version__
    return __version__


def check_workers(client) -> int:
    """The number of workers, after checking each runs this apu-gateway version (a worker without
    the package, or with another version, would fail every task or diagnose differently)."""
    from gateway import __version__
    try:
        found = client.run(_gateway_version)
    except Exception as exc:  # the function cannot even be unpickled where gateway is missing
        raise UsageError(f"the cluster's workers cannot run apu-gateway: {type(exc).__name__}: {exc}; "
                         "install apu-gateway[fleet] in every worker's Python") from None
    if not found:
        raise UsageError("the cluster has no workers (start some: dask worker tcp://HOST:PORT)")
    other = {w: v for w, v in found.items() if v != __version__}
    if other:
        raise UsageError(f"workers run another apu-gateway than this {__version__}: "
                         + ", ".join(f"{w} {v}" for w, v in sorted(other.items())))
    return len(found)
