"""The player's core with data: schedule, selection, lateness statistics, and the pacer on a fake clock."""

from __future__ import annotations

import math

import can
import numpy as np
import pytest

from gateway.errors import UsageError
from sim.player import (FrameSelection, LatenessStats, Pacer, PlaybackSchedule, outgoing, parse_can_id,
                        parse_channel_map, schedule_offsets)


def test_schedule_is_recorded_offsets_at_1x():
    assert schedule_offsets([5.0, 5.01, 5.03, 6.0]) == pytest.approx([0.0, 0.01, 0.03, 1.0])


@pytest.mark.parametrize("speed", [0.5, 2.0, 10.0])
def test_speed_divides_every_offset(speed):
    ts = [0.0, 0.01, 0.025, 0.4, 1.7]
    assert schedule_offsets(ts, speed=speed) == pytest.approx([t / speed for t in ts])


def test_skip_cuts_only_long_gaps_and_keeps_the_rest_absolute():
    ts = [0.0, 0.01, 10.01, 10.02, 70.02]
    s = PlaybackSchedule(skip=1.0)
    offs = [s.offset(t) for t in ts]
    assert offs == pytest.approx([0.0, 0.01, 1.01, 1.02, 2.02])
    assert s.cut_s == pytest.approx(9.0 + 59.0)


def test_skip_and_speed_combine():
    assert schedule_offsets([0.0, 5.0, 5.5], speed=2.0, skip=1.0) == pytest.approx([0.0, 0.5, 0.75])


def test_backwards_timestamps_play_at_once_and_are_counted():
    s = PlaybackSchedule()
    offs = [s.offset(t) for t in [1.0, 1.2, 1.1, 1.3]]
    assert offs == pytest.approx([0.0, 0.2, 0.2, 0.4])
    assert s.backwards == 1


def test_a_new_pass_continues_one_mean_gap_after_the_last_frame():
    s = PlaybackSchedule(speed=2.0)
    first = [s.offset(t) for t in (0.0, 0.1, 0.2)]
    s.new_pass()
    second = [s.offset(t) for t in (0.0, 0.1, 0.2)]
    assert first == pytest.approx([0.0, 0.05, 0.1])
    assert second == pytest.approx([0.15, 0.2, 0.25])


@pytest.mark.parametrize("speed", [0.0, -1.0, math.inf, math.nan])
def test_bad_speed_is_a_usage_error(speed):
    with pytest.raises(UsageError, match="--speed"):
        PlaybackSchedule(speed=speed)


def test_lateness_percentiles_match_numpy_and_early_counts_as_zero():
    rng = np.random.default_rng(1)
    values = rng.exponential(0.0002, 1000)
    st = LatenessStats()
    for v in values:
        st.add(float(v))
    st.add(-0.001)  # early (cannot happen with the pacer, but must not make p50 negative)
    ref = np.append(values, 0.0)
    s = st.summary()
    assert s.n == 1001
    assert s.p50_ms == pytest.approx(np.percentile(ref, 50) * 1e3)
    assert s.p99_ms == pytest.approx(np.percentile(ref, 99) * 1e3)
    assert s.max_ms == pytest.approx(ref.max() * 1e3)
    assert "p99" in s.text()


def test_empty_lateness_says_so():
    assert "no frames" in LatenessStats().summary().text()


def _m(i, rx=True, ch="can0"):
    return can.Message(arbitration_id=i, data=b"\x01", is_rx=rx, channel=ch)


def test_selection_by_direction_id_and_channel():
    sel = FrameSelection(rx_only=True, ids=frozenset({0x140, 0x141}), exclude_ids=frozenset({0x141}),
                         channel_map={"can0": "vcanA"})
    assert sel.route(_m(0x140)) == (None, "vcanA")
    assert sel.route(_m(0x140, rx=False)) == ("tx", None)
    assert sel.route(_m(0x141)) == ("id", None)
    assert sel.route(_m(0x142)) == ("id", None)
    assert sel.route(_m(0x140, ch="can1")) == ("channel", None)
    assert FrameSelection(rx_only=False).route(_m(0x7FF, rx=False)) == (None, None)


def test_outgoing_keeps_content_and_drops_recorded_timestamp():
    m = can.Message(timestamp=123.0, arbitration_id=0x18FECA80, is_extended_id=True, data=bytes(range(12)),
                    is_fd=True, bitrate_switch=True, channel="can3", is_rx=False)
    o = outgoing(m, "vcan0")
    assert (o.arbitration_id, o.is_extended_id, bytes(o.data), o.is_fd, o.bitrate_switch, o.channel) == \
        (0x18FECA80, True, bytes(range(12)), True, True, "vcan0")
    assert o.timestamp == 0.0


@pytest.mark.parametrize("text,value", [("140", 0x140), ("0x18FECA80", 0x18FECA80), (" 7ff ", 0x7FF)])
def test_parse_can_id_hex(text, value):
    assert parse_can_id(text) == value


@pytest.mark.parametrize("text", ["zz", "", "0x200000000"])
def test_parse_can_id_rejects(text):
    with pytest.raises(UsageError):
        parse_can_id(text)


def test_parse_channel_map():
    assert parse_channel_map(["can0=vcan0", "1 = vcan1"]) == {"can0": "vcan0", "1": "vcan1"}
    for bad in (["can0"], ["=x"], ["a=b", "a=c"]):
        with pytest.raises(UsageError, match="--map"):
            parse_channel_map(bad)


class FakeClock:
    """A clock that sleeps exactly (records each sleep) and ticks 1 us per read."""

    def __init__(self):
        self.now = 100.0
        self.sleeps = []

    def __call__(self):
        self.now += 1e-6
        return self.now

    def sleep(self, s):
        self.sleeps.append(s)
        self.now += s


def test_pacer_sleeps_to_the_spin_margin_then_spins_to_the_due_time():
    c = FakeClock()
    p = Pacer(clock=c, sleep=c.sleep, spin_s=0.0005)
    due = p.wait_until(0.010)
    assert due == pytest.approx(p.start + 0.010)
    assert c.now >= due
    assert c.sleeps and c.sleeps[0] == pytest.approx(0.0095, abs=1e-5)
    n = len(c.sleeps)
    p.wait_until(0.0102)  # 0.2 ms ahead of the clock or less: spin only, no sleep
    assert len(c.sleeps) == n
