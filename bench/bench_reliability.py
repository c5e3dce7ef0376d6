"""Reliability under load and over time (issue 7, items 5 and 6).

load_virtual_fps / load_virtual_lost
    8,000 frames/s (a fully loaded 1 Mbit/s classic bus) offered on python-can's virtual bus for 60 s
    (--quick: 5 s): the simulator's healthy ECU traffic (180 frames/s) plus unrelated ids (standard and
    extended) filling the rest, sent by a sender thread on an absolute schedule (frame k due at
    T0 + t_k; the sender sleeps until the next frame is due and then sends everything due, so the
    average rate is exact). The gateway is `run_live` with an McapLog, as `apugw run` runs it.
    lost = frames offered - frames in the log's /can/frames rx (the multiset of (id, data) is compared
    too); load_virtual_fps = frames logged / wall time from the first frame offered to the last one
    logged. Beside them: the offered rate itself (load_offered_fps) and python-can's own consumer of the
    same load, Notifier + BufferedReader + Logger(.log) as `python -m can.logger` runs
    (load_pycan_logger_fps, load_pycan_logger_lost). Also counted: fault events raised during the load
    (the ECU traffic is healthy, so any is a false alarm caused by the load).

soak_false_alarms_per_hour
    At least 10 simulated operating hours (--quick: 1 h) of healthy cycles: random_scenario seeds (each a
    different profile, unit-to-unit spread and noise), 150 s each, through the Pipeline with a
    CollectingSink, default configuration, as fast as the CPU allows (two processes). Raised fault
    events per operating hour; beside it the paper's "traditional" fixed thresholds on raw
    measurements (ThresholdBaseline, on exactly the vectors the method sees, with the same 0.2 s
    raise time as the alarm latch) on the same cycles.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

HERE = Path(__file__).resolve().parent
for _p in (str(HERE), str(HERE.parent)):
    if _p not in sys.path:
        sys.path.insert(0, _p)

import can  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench.figure import Figure  # noqa: E402

OFFERED_FPS = 8000.0
CYCLE_S = 150.0


# ----------------------------------------------------------------------------- the offered load

def offered_load(duration_s: float, seed: int = 1) -> list[tuple[float, int, bool, bytes]]:
    """(t from start, id, extended, data), time order: healthy ECU traffic plus unrelated ids to OFFERED_FPS."""
    from sim.scenario import random_scenario, run_scenario
    sim = run_scenario(random_scenario(seed, duration_s=max(duration_s, 10.0)))
    t0 = sim.frames[0].timestamp
    items = [(f.timestamp - t0, f.arbitration_id, f.is_extended_id, bytes(f.data)) for f in sim.frames
             if f.timestamp - t0 < duration_s]
    n_other = int(OFFERED_FPS * duration_s) - len(items)
    step = duration_s / n_other
    for k in range(n_other):
        if k % 4 == 3:
            fid, ext = 0x18FF0000 + (k % 200), True            # J1939-style traffic of other nodes
        else:
            fid, ext = 0x600 + (k % 160), False
        items.append((k * step + step / 2, fid, ext, (k & 0xFFFFFFFFFFFFFFFF).to_bytes(8, "little")))
    items.sort(key=lambda x: x[0])
    return items


class Sender(threading.Thread):
    """Sends `items` on a virtual channel on an absolute schedule (sleeps, never busy-waits: the GIL)."""

    def __init__(self, channel: str, items):
        super().__init__(daemon=True)
        self.channel, self.items = channel, items
        self.sent = 0
        self.wall_s = 0.0
        self.first_wall = None

    def run(self):
        bus = can.Bus(interface="virtual", channel=self.channel)
        msgs = [can.Message(arbitration_id=i, is_extended_id=e, data=d) for _, i, e, d in self.items]
        due = [t for t, *_ in self.items]
        try:
            start = time.perf_counter()
            self.first_wall = time.time()
            n = len(msgs)
            k = 0
            while k < n:
                now = time.perf_counter() - start
                if due[k] > now:
                    time.sleep(due[k] - now)
                    now = time.perf_counter() - start
                while k < n and due[k] <= now:
                    bus.send(msgs[k])
                    k += 1
            self.sent = k
            self.wall_s = time.perf_counter() - start
        finally:
            bus.shutdown()


def _wait_for_receivers(channel: str, n: int, timeout: float = 10.0) -> None:
    from can.interfaces import virtual
    deadline = time.monotonic() + timeout
    while len(virtual.channels.get(channel, ())) < n and time.monotonic() < deadline:
        time.sleep(0.005)


def load_gateway(duration_s: float, workdir: Path) -> dict:
    """The gateway (run_live + McapLog) under the offered load; what it logged."""
    from gateway.config import load_config
    from gateway.contract import load_database
    from gateway.pipeline import Pipeline
    from gateway.stages import ShellState
    from gateway.recording import McapLog
    from gateway.recording.reader import iter_frames, iter_json
    from gateway.runtime.live import StopFlag, run_live

    items = offered_load(duration_s)
    channel = f"load{os.getpid()}_{time.monotonic_ns()}"
    path = workdir / "load.mcap"
    log = McapLog(path, metadata={"command": "bench_reliability load"})
    pipeline = Pipeline(load_database(), load_config(), log, ts_source="bus")
    stop = StopFlag()
    res: dict = {}
    gw = threading.Thread(target=lambda: res.setdefault(
        "live", run_live(lambda: can.Bus(interface="virtual", channel=channel), pipeline, stop, clock=time.time,
                         shell=ShellState(log=log))),
        daemon=True)
    gw.start()
    _wait_for_receivers(channel, 1)
    sender = Sender(channel, items)
    sender.start()
    sender.join()
    deadline = time.monotonic() + 30.0          # let the gateway drain its receive queue
    while pipeline.stats.frames_rx < sender.sent and time.monotonic() < deadline:
        time.sleep(0.01)
    t_done = time.time()
    stop.stop = True
    gw.join(30)
    log.close()
    rx = Counter()
    n_rx = 0
    for m, d in iter_frames(path):
        if d == "rx":
            rx[(m.arbitration_id, m.is_extended_id, bytes(m.data))] += 1
            n_rx += 1
    offered = Counter((i, e, d) for _, i, e, d in items[: sender.sent])
    health = list(iter_json(path, "/apu/health"))
    raised = [h for h in health if h.get("event") and h["event"]["kind"] == "raised"]
    return {"offered": sender.sent, "offered_fps": sender.sent / sender.wall_s, "logged": n_rx,
            "lost": sender.sent - n_rx, "same_frames": rx == offered,
            "fps": n_rx / (t_done - sender.first_wall), "raised": len(raised),
            "final_health": pipeline.health_state, "tx": pipeline.stats.frames_tx,
            "log_errors": log.log_errors, "vectors": pipeline.stats.vectors}


def load_pycan_logger(duration_s: float, workdir: Path) -> dict:
    """python-can's own consumer of the same load: Notifier + BufferedReader + Logger (can.logger's way)."""
    from gateway.recording.logfiles import read_frames
    items = offered_load(duration_s)
    channel = f"pyc{os.getpid()}_{time.monotonic_ns()}"
    path = workdir / "pycan.log"
    bus = can.Bus(interface="virtual", channel=channel)
    reader = can.BufferedReader()
    logger = can.Logger(str(path))
    notifier = can.Notifier(bus, [reader, logger], timeout=0.02)
    sender = Sender(channel, items)
    sender.start()
    sender.join()
    got = 0
    deadline = time.monotonic() + 30.0
    while got < sender.sent and time.monotonic() < deadline:
        while reader.get_message(timeout=0.01) is not None:
            got += 1
    t_done = time.time()
    notifier.stop()
    logger.stop()
    bus.shutdown()
    logged = sum(1 for _ in read_frames(path, []))
    return {"offered": sender.sent, "logged": logged, "lost": sender.sent - logged,
            "fps": logged / (t_done - sender.first_wall), "buffered": got}


# ----------------------------------------------------------------------------- soak

def soak_cycle(seed: int) -> dict:
    """One healthy cycle through the Pipeline: raised events of the method and of ThresholdBaseline."""
    from gateway.config import load_config
    from gateway.contract import load_database
    from gateway.diagnosis.baselines import ThresholdBaseline
    from gateway.pipeline import CollectingSink, Pipeline
    from sim.scenario import random_scenario, run_scenario

    cfg = load_config()
    sim = run_scenario(random_scenario(seed, duration_s=CYCLE_S))
    sink = CollectingSink(keep_frames=False, topics={"/apu/health"})
    p = Pipeline(load_database(), cfg, sink, ts_source="recorded")
    base = ThresholdBaseline(cfg)
    raise_s = float(cfg["alarms"]["raise_s"])
    state = {"since": None, "latched": False, "alarms": 0, "current": None}

    def observe(m, step):
        d = base.step(m).decision
        if d == "healthy":
            state["since"], state["latched"], state["current"] = None, False, None
            return
        if d != state["current"]:
            state["since"], state["latched"], state["current"] = m.t, False, d
        if not state["latched"] and m.t - state["since"] >= raise_s - 1e-9:
            state["latched"] = True
            state["alarms"] += 1
    p.observers.append(observe)
    for f in sim.frames:
        p.on_frame(f)
    p.finish()
    raised = [h["event"] for h in sink.records.get("/apu/health", []) if h.get("event")
              and h["event"]["kind"] == "raised"]
    span = sim.frames[-1].timestamp - sim.frames[0].timestamp
    return {"seed": seed, "hours": span / 3600.0, "raised": [(e["fault"]) for e in raised],
            "baseline_alarms": state["alarms"], "errors": dict(p.stats.errors)}


def soak(hours: float, processes: int = 2) -> dict:
    n = max(1, int(round(hours * 3600.0 / CYCLE_S)))
    seeds = [1000 + k for k in range(n)]
    ctx = mp.get_context("fork")
    with ctx.Pool(processes) as pool:
        results = pool.map(soak_cycle, seeds, chunksize=1)
    total_h = sum(r["hours"] for r in results)
    raised = Counter(f for r in results for f in r["raised"])
    return {"hours": total_h, "cycles": n, "raised": sum(raised.values()), "by_fault": dict(raised),
            "seeds_with_alarm": {r["seed"]: r["raised"] for r in results if r["raised"]},
            "baseline_alarms": sum(r["baseline_alarms"] for r in results),
            "cycles_with_alarm": sum(1 for r in results if r["raised"]),
            "frame_errors": sum(sum(r["errors"].values()) for r in results)}


# ----------------------------------------------------------------------------- bench protocol

def run(quick: bool) -> list[Figure]:
    duration = 5.0 if quick else 60.0
    hours = 1.0 if quick else 10.0
    figs: list[Figure] = []
    with tempfile.TemporaryDirectory() as d:
        g = load_gateway(duration, Path(d))
        b = load_pycan_logger(duration, Path(d))
    figs.append(Figure("load_virtual_fps", g["fps"], "load_offered_fps", g["offered_fps"],
                       f"{duration:.0f} s, {g['offered']:,} frames offered; frames and bytes equal: "
                       f"{g['same_frames']}; {g['vectors']:,} vectors, {g['raised']} faults raised, "
                       f"final health {g['final_health']}, {g['log_errors']} log errors"))
    figs.append(Figure("load_virtual_lost", g["lost"], "load_pycan_logger_lost", b["lost"],
                       f"python-can Notifier+BufferedReader+Logger(.log) on the same load: "
                       f"{b['fps']:,.0f} frames/s logged, {b['buffered']:,} buffered"))
    figs.append(Figure("load_pycan_logger_fps", b["fps"], "load_offered_fps", g["offered_fps"],
                       "python-can's own consumer, for comparison with load_virtual_fps"))
    t0 = time.perf_counter()
    s = soak(hours)
    wall = time.perf_counter() - t0
    figs.append(Figure("soak_false_alarms_per_hour", s["raised"] / s["hours"],
                       "soak_threshold_false_alarms_per_hour", s["baseline_alarms"] / s["hours"],
                       f"{s['hours']:.1f} operating h in {s['cycles']} healthy 150-s cycles (random profiles, "
                       f"units, noise), default config, {wall:.0f} s wall; raised by fault: {s['by_fault'] or 'none'}; "
                       f"{s['cycles_with_alarm']} cycles with an alarm (random_scenario seeds: {s['seeds_with_alarm'] or 'none'})"))
    figs.append(Figure("soak_operating_h", s["hours"], None, None, "simulated operating hours of the soak"))
    return figs


if __name__ == "__main__":
    import argparse
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    for f in run(a.quick):
        print(f)
