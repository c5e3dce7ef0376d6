"""The gateway's own speed: decode path, replay through the whole pipeline, live load, latency.

decode_fps            FastDecoder.decode (incl. E2E CRC and range checks) on recorded ECU frames,
                      beside decode_cantools_fps: plain Database.decode_message per frame.
replay_fps            frames/s through the whole pipeline including the MCAP log (one core) for a log
                      of a fully loaded 1 Mbit/s bus: the ECU's own traffic (~180 frames/s) and
                      other nodes' frames (ids outside the DBC) to 8,000 frames/s in all, the traffic
                      the live benchmark offers. Every frame is logged, looked up, counted and
                      scheduled; the ECU's are decoded, E2E-checked and assembled, each vector runs
                      the EKF + classifier, the gateway's frames are encoded, every topic logged.
                      Beside it replay_cantools_log_fps on the same log: every frame as a JSON record
                      into MCAP, and what cantools decodes as a second one (what a notebook would do,
                      without any diagnosis).
replay_ecu_only_fps   the same on the ECU's traffic alone: a diagnosis step every 3.6 frames, so
                      the figure is bound by the step (~5,500 steps/s); beside it the log's
                      real-time factor (seconds of log replayed per second).
live_sustained_fps    8,000 frames/s offered on python-can's virtual bus (ECU traffic plus unrelated
live_lost_frames      ids) for 30 s (--quick: 5 s) to the live loop with an MCAP log; lost = offered
                      minus frames in the log; beside live_offered_fps.
latency_p99_ms        wall time from sending the frame that completes a measurement vector to the
                      GW_HealthStatus it causes (health-state changes, on the virtual bus), p99; beside
                      the virtual bus's own send->recv latency p99 (virtual_bus_p99_ms).
foxglove_replay_fps   replay_fps's run with the Foxglove live view teed beside the MCAP log and one
                      client (another process, bench/foxglove_client.py) subscribed to every channel,
                      unpaced; beside replay_fps. Skipped without foxglove-sdk and websockets.
foxglove_latency_p99_ms  latency_p99_ms with the pipeline serving the live view and that client
                      subscribed to every channel; beside latency_p99_ms.
"""

from __future__ import annotations

import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


from bench.figure import Figure  # noqa: E402 (after the path is set)


def _frames(duration: float, fault: str | None = None, seed: int = 11):
    from sim.scenario import Scenario, run_scenario
    return run_scenario(Scenario(duration_s=duration, seed=seed, fault=fault)).frames


def bench_decode(frames):
    from gateway.codec.decode import FastDecoder
    from gateway.contract import load_database
    db = load_database()
    dec = FastDecoder(db)
    items = [(m.arbitration_id, m.is_extended_id, bytes(m.data), m.timestamp) for m in frames]
    t0 = time.perf_counter()
    for fid, ext, data, t in items:
        dec.decode(fid, ext, data, t)
    ours = len(items) / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for fid, ext, data, t in items:
        db.decode_message(fid, data)
    ref = len(items) / (time.perf_counter() - t0)
    return ours, ref


def bench_replay(frames, extra_sink=None, reference: bool = True):
    """(pipeline frames/s, reference frames/s or None); `extra_sink` is teed beside the MCAP log."""
    from mcap.writer import Writer
    import json
    from gateway.config import load_config
    from gateway.contract import load_database
    from gateway.pipeline import Pipeline
    from gateway.stages import ShellState
    from gateway.recording import McapLog
    db = load_database()
    cfg = load_config()
    with tempfile.TemporaryDirectory() as d:
        log = McapLog(Path(d) / "r.mcap")
        if extra_sink is not None:
            from gateway.runtime.sinks import TeeSink
            p = Pipeline(db, cfg, TeeSink(log, extra_sink), ts_source="recorded")
        else:
            p = Pipeline(db, cfg, log, ts_source="recorded")
        shell = ShellState(log=log)
        t0 = time.perf_counter()
        for m in frames:
            p.on_frame(m, shell)
        p.finish(shell)
        log.close()
        ours = len(frames) / (time.perf_counter() - t0)
        if not reference:
            return ours, None
        with open(Path(d) / "b.mcap", "wb") as fh:
            w = Writer(fh)
            w.start()
            sid = w.register_schema("s", "jsonschema", b"{}")
            fid = w.register_channel("/frames", "json", sid)
            cid = w.register_channel("/decoded", "json", sid)
            t0 = time.perf_counter()
            for m in frames:
                ns = int(m.timestamp * 1e9)
                w.add_message(fid, ns, json.dumps({"t": m.timestamp, "id": m.arbitration_id,
                                                   "data": m.data.hex()}).encode(), ns)
                try:
                    v = db.decode_message(m.arbitration_id, m.data, decode_choices=False)
                except Exception:
                    continue
                w.add_message(cid, ns, json.dumps({"t": m.timestamp, **{k: float(x) for k, x in v.items()}}).encode(), ns)
            w.finish()
            ref = len(frames) / (time.perf_counter() - t0)
    return ours, ref


def bench_live(duration: float, rate: float = 8000.0):
    """Offer `rate` frames/s (ECU frames plus unrelated ids) on a virtual bus to run_live; count what the log holds."""
    import can
    from gateway.config import load_config
    from gateway.contract import load_database
    from gateway.pipeline import Pipeline
    from gateway.stages import ShellState
    from gateway.recording import McapLog
    from gateway.recording.reader import iter_frames
    from gateway.runtime.live import StopFlag, run_live
    db = load_database()
    cfg = load_config()
    ecu = _frames(min(duration, 60.0) + 1.0)
    n = int(duration * rate)
    filler = can.Message(arbitration_id=0x6A0, data=bytes(8), is_extended_id=False)
    ch = f"bench-live-{time.time_ns()}"
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "live.mcap"
        log = McapLog(path)
        p = Pipeline(db, cfg, log, ts_source="bus")
        stop = StopFlag()
        gw_bus = can.Bus(interface="virtual", channel=ch)
        tx = can.Bus(interface="virtual", channel=ch)
        th = threading.Thread(target=run_live, args=(lambda: gw_bus, p, stop), kwargs={"shell": ShellState(log=log)},
                              daemon=True)
        th.start()
        time.sleep(0.2)
        # ECU traffic at its own rate (~180/s); the rest of the offered rate is unrelated traffic
        ecu_rate = len(ecu) / ecu[-1].timestamp
        t0 = time.perf_counter()
        sent = 0
        k_ecu = 0
        for i in range(n):
            due = t0 + i / rate
            while True:
                now = time.perf_counter()
                if now >= due:
                    break
                if due - now > 0.002:
                    time.sleep(0.001)
            if k_ecu < len(ecu) and ecu[k_ecu].timestamp <= (now - t0) * 1.0 and (i % max(1, int(rate / ecu_rate))) == 0:
                msg = ecu[k_ecu]
                k_ecu += 1
            else:
                msg = filler
            tx.send(msg)
            sent += 1
        offered = sent / (time.perf_counter() - t0)
        time.sleep(0.5)
        stop.stop = True
        th.join(10)
        log.close()
        tx.shutdown()
        logged = sum(1 for _m, dr in iter_frames(path) if dr == "rx")
    return offered, sent, logged


def bench_latency(samples: int = 300, sink=None):
    """Frame that completes a vector -> the GW_HealthStatus it causes, through the live loop on a virtual bus.

    The live loop runs with a long tick so that every GW_HealthStatus is sent from inside the
    on_frame of the frame just received (periodic ones fall due at frame time); the latency of a
    GW_HealthStatus is its send time (the virtual bus's timestamp) minus the send time of the last
    ECU frame. Both ends share one process, so the figure includes the gateway thread's wait for
    the GIL after the ECU's send (up to the 5 ms switch interval), as two processes would include
    the OS scheduler's.
    """
    import can
    import numpy as np
    from gateway.config import load_config
    from gateway.contract import load_database
    from gateway.pipeline import Pipeline
    from gateway.runtime.live import StopFlag, run_live
    from gateway.runtime.sinks import NullSink
    db = load_database()
    cfg = load_config()
    frames = _frames(60.0)
    ch = f"bench-lat-{time.time_ns()}"
    p = Pipeline(db, cfg, sink if sink is not None else NullSink(), ts_source="bus")
    stop = StopFlag()
    gw_bus = can.Bus(interface="virtual", channel=ch)
    ecu = can.Bus(interface="virtual", channel=ch)
    th = threading.Thread(target=run_live, args=(lambda: gw_bus, p, stop), kwargs={"tick_s": 5.0}, daemon=True)
    th.start()
    hs_id = db.get_message_by_name("GW_HealthStatus").frame_id
    lat = []
    t_first = frames[0].timestamp
    wall0 = time.perf_counter()
    last_sent = None
    for f in frames:
        due = wall0 + (f.timestamp - t_first)
        while True:
            now = time.perf_counter()
            if now >= due:
                break
            r = ecu.recv(0.0002)
            if r is not None and r.arbitration_id == hs_id and last_sent is not None:
                # the virtual bus stamps a frame with time.time() when it is sent: the gateway's send
                # time, free of this thread's own wait for the GIL to read it
                lat.append(r.timestamp - last_sent)
        last_sent = time.time()
        ecu.send(f)
        if len(lat) >= samples:
            break
    stop.stop = True
    th.join(5)
    bus_lat = []
    a = can.Bus(interface="virtual", channel=ch + "x")
    b = can.Bus(interface="virtual", channel=ch + "x")
    for _ in range(500):
        t0 = time.perf_counter()
        a.send(frames[0])
        b.recv(1)
        bus_lat.append(time.perf_counter() - t0)
    a.shutdown()
    b.shutdown()
    ecu.shutdown()
    p99 = float(np.percentile(lat, 99)) * 1e3 if lat else float("nan")
    return p99, float(np.percentile(bus_lat, 99)) * 1e3, len(lat)


def run(quick: bool = False) -> list:
    frames = _frames(40.0 if quick else 150.0, fault="egt_overtemp")
    from gateway.recording.jsontext import HAVE_ORJSON
    json_numbers = "orjson" if HAVE_ORJSON else "float.__repr__ (orjson not installed)"
    dec, dec_ref = bench_decode(frames)
    from sim.scenario import with_other_nodes
    loaded = with_other_nodes(frames)
    rep, rep_ref = bench_replay(loaded)
    rep_ecu, _ = bench_replay(frames)
    log_s = frames[-1].timestamp - frames[0].timestamp
    offered, sent, logged = bench_live(5.0 if quick else 30.0)
    p99, bus_p99, n = bench_latency(100 if quick else 300)
    served = _foxglove_figures(loaded, rep, p99, 100 if quick else 300)
    return [
        Figure("decode_fps", dec, "decode_cantools_fps", dec_ref, f"{len(frames):,} ECU frames"),
        Figure("replay_fps", rep, "replay_cantools_log_fps", rep_ref,
               f"a fully loaded bus ({len(loaded) / log_s:,.0f} frames/s: ECU + other nodes), whole pipeline + MCAP, "
               f"one core; per-step JSON numbers by {json_numbers}; target >= 50,000"),
        Figure("replay_ecu_only_fps", rep_ecu, "replay_ecu_only_realtime_factor", rep_ecu * log_s / len(frames),
               f"the ECU's {len(frames) / log_s:,.0f} frames/s alone: a diagnosis step every "
               f"{len(frames) / (log_s / 0.02):.1f} frames"),
        Figure("live_sustained_fps", logged / (5.0 if quick else 30.0), "live_offered_fps", offered,
               f"{sent:,} offered, {logged:,} in the log"),
        Figure("live_lost_frames", float(sent - logged), "live_offered_frames", float(sent), "target 0"),
        Figure("latency_p99_ms", p99, "virtual_bus_p99_ms", bus_p99, f"{n} GW_HealthStatus responses; target <= 2 ms"),
    ] + served


def _foxglove_figures(loaded, rep: float, p99: float, samples: int) -> list:
    """foxglove_replay_fps beside replay_fps and foxglove_latency_p99_ms beside latency_p99_ms."""
    try:
        import foxglove  # noqa: F401
        import websockets  # noqa: F401
    except ImportError as exc:
        print(f"  (foxglove figures skipped: {exc})")
        return []
    from bench.foxglove_client import served
    from gateway.contract import load_database
    db = load_database()
    with served(db) as view:
        fox_rep, _ = bench_replay(loaded, extra_sink=view.sink, reference=False)
        counts = dict(vars(view.server.counts))
    with served(db) as lat_view:
        fox_p99, _bus, n = bench_latency(samples, sink=lat_view.sink)
    return [
        Figure("foxglove_replay_fps", fox_rep, "replay_fps", rep,
               f"the same log served live, one client subscribed to every channel: {counts['served']:,} messages "
               f"served, {view.received if view.received is not None else '?'} received, "
               f"{counts['outbox_full_notices']} outbox-full notices"),
        Figure("foxglove_latency_p99_ms", fox_p99, "latency_p99_ms", p99,
               f"{n} GW_HealthStatus responses, every record built and served to one client"),
    ]
