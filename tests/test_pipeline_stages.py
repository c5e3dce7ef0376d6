"""The pipeline's stages on their own (gateway.stages): the rules their docstrings state."""

from __future__ import annotations

import math

from gateway.codec.e2e import CounterMonitor
from gateway.stages import CommSupervisor, FrameClock, TransmitSchedule


def test_frame_clock_uses_good_times_and_ignores_one_corrupted_stamp():
    c = FrameClock(max_gap_s=2.0)
    assert c.accept(10.0) == (10.0, True, None) and c.now == 10.0
    assert c.accept(math.nan) == (10.0, False, "timestamp_invalid")
    assert c.accept(math.inf)[1:] == (False, "timestamp_invalid")
    assert c.accept(5000.0) == (5000.0, False, "timestamp_jump")        # one frame far off
    assert c.now == 10.0 and c.frame_t == 10.0
    assert c.accept(10.01) == (10.01, True, None)                        # the clock was not moved
    assert c.accept(3.0) == (3.0, False, "timestamp_backwards")
    assert c.accept(10.0095) == (10.0095, True, None)                    # within 1 ms back: fine
    assert c.accept(10.005) == (10.005, True, "timestamp_backwards")     # more than 1 ms back: used, counted
    assert c.frame_t == 10.01


def test_frame_clock_believes_a_new_time_base_confirmed_by_the_next_frame():
    c = FrameClock(max_gap_s=2.0)
    c.accept(100.0)
    assert c.accept(1.0)[1:] == (False, "timestamp_backwards")
    assert c.accept(1.02) == (1.02, True, "time_base")
    assert c.rebased_from == 100.0 and c.now == 1.02 and c.frame_t == 1.02
    assert c.accept(1.04) == (1.04, True, None)


def test_frame_clock_advances_with_ticks_but_never_back():
    c = FrameClock(max_gap_s=2.0)
    c.accept(1.0)
    assert c.advance(1.5) == 1.5 and c.advance(1.2) == 1.5
    assert c.frame_t == 1.0
    assert c.accept(1.4) == (1.4, True, None) and c.now == 1.5       # a frame queued before the tick


def test_transmit_schedule_keeps_periods_without_catch_up_bursts():
    s = TransmitSchedule({"health": 0.1, "stats": 1.0})
    assert s.due("health", 0.0) and not s.due("health", 0.05) and s.due("health", 0.1)
    assert s.next_due["health"] == 0.2
    assert s.due("health", 5.0) and s.next_due["health"] == 5.1           # late by > a period: no burst
    s.sent("health", 5.05)
    assert s.next_due["health"] == 5.05 + 0.1 and not s.due("health", 5.1)
    s.settle()
    assert s.earliest == -math.inf                                         # stats has no deadline yet
    s.due("stats", 5.1)
    s.settle()
    assert s.earliest == 5.05 + 0.1
    s.restart()
    assert s.earliest == -math.inf and s.next_due == {"health": None, "stats": None}


def test_comm_supervisor_needs_every_message_fresh_and_no_stuck_counter():
    counters = CounterMonitor()
    c = CommSupervisor(("A", "B"), counters, silence_timeout_s=0.5, stuck_limit=3)
    c.good_frame("A", 1.0)
    assert c.check(1.0) is None and not c.ok                              # B never seen
    c.good_frame("B", 1.1)
    assert c.check(1.1) is True and c.check(1.2) is None
    assert c.check(1.55) is False and "A" in c.reason(1.55) and "B" not in c.reason(1.55)
    c.good_frame("A", 1.56)
    assert c.check(1.56) is True
    for _ in range(4):
        counters.check("B", 7)                                             # the same counter again and again
    assert c.check(1.57) is False and c.reason(1.57) == "rolling counter stuck: B"
    assert c.due(2.0) and not c.due(2.005) and c.due(2.01)
    c.restart()
    assert c.last_good == {} and c.due(0.0)


def test_message_rates_are_counts_per_second_between_records():
    from collections import Counter

    from gateway.stages import MessageRates
    r = MessageRates()
    assert r.since_last(1.0, Counter(A=10)) == {}                         # no record before
    assert r.since_last(3.0, Counter(A=30, B=4)) == {"A": 10.0, "B": 2.0}
    assert r.since_last(3.0, Counter(A=31)) == {}                         # no time passed
    r.restart()
    assert r.since_last(10.0, Counter(A=50)) == {}


def test_the_shells_state_is_an_argument_the_pipeline_reports_and_never_writes():
    """Log health, kernel drops and transmit errors come with each call (ShellState): the heartbeat's
    LogState and the /gateway/stats record say them; the pipeline keeps no copy and changes nothing."""
    import dataclasses

    from gateway.config import load_config
    from gateway.contract import load_database
    from gateway.pipeline import CollectingSink, Pipeline
    from gateway.stages import ShellState
    from sim.scenario import Scenario, run_scenario

    class FailedLog:
        failed, log_errors = True, 4

    db = load_database()
    frames = run_scenario(Scenario(duration_s=3.0, seed=2)).frames
    hb_id = db.get_message_by_name("GW_Heartbeat").frame_id
    runs = {}
    for name, shell in (("none", None), ("failed", ShellState(log=FailedLog(), kernel_drops=7, tx_errors=3))):
        sink = CollectingSink()
        p = Pipeline(db, load_config(), sink, ts_source="recorded")
        before = dataclasses.replace(shell) if shell is not None else None
        out = [f for m in frames for f in (p.on_frame(m, shell) if shell is not None else p.on_frame(m))]
        p.finish(shell) if shell is not None else p.finish()
        assert not hasattr(p, "log") and shell == before           # nothing kept, nothing written
        hb = [db.decode_message(f.arbitration_id, f.data) for f in out if f.arbitration_id == hb_id]
        runs[name] = (hb, sink.records["/gateway/stats"][-1])
    hb, stats = runs["failed"]
    assert hb and all(str(h["LogState"]) == "ERROR" for h in hb)
    assert (stats["dropped"], stats["log_errors"], stats["tx_errors"]) == (7, 4, 3)
    hb, stats = runs["none"]
    assert hb and all(str(h["LogState"]) == "OFF" for h in hb)
    assert (stats["dropped"], stats["log_errors"], stats["tx_errors"]) == (0, 0, 0)
