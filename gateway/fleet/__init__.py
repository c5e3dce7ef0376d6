"""Fleet scale: many recorded cycles of many units replayed on a Dask cluster and trended per unit.

    from gateway.fleet.task import replay_log          # one log -> LogResult (runs on a worker)
    from gateway.fleet.engine import dask_client       # a LocalCluster, or an existing scheduler
    from gateway.fleet.client import run_fleet         # submit, gather (as_completed), write in cycle order
    from gateway.fleet.history import FleetFaultHistory  # the fault history, written by the client
    from gateway.fleet.table import fleet_table        # per unit: cycles, faults, worst margin, forecast

Embarrassingly parallel across logs, sequential within one: one task per log; a task gets a path (not
data) and loads the DBC and configuration in its worker; the client alone writes the trend store and
the fault history. dask and distributed are the optional extra `apu-gateway[fleet]`; nothing here
imports them at module level except gateway.fleet.engine.
"""
