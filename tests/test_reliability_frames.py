"""Bad frames never crash the gateway, are never lost, are counted by kind and are never an engine fault.

Property-based (hypothesis) on a pipeline warmed up on healthy traffic: a second of healthy traffic
with one to a few bad frames spliced in (unknown ids, wrong DLC, remote and error frames, FD on ECU
ids, counters that jump / repeat / run backwards, CRC failures, "not available" and out-of-range
values, timestamps that go backwards / jump / are NaN, duplicates, reordering, bursts, frames on the
gateway's own ids, arbitrary frames). Then named cases, each with exact expectations.

What every case asserts:
- Pipeline.on_frame never raises;
- every frame fed is in /can/frames, in order (CollectingSink), or count and bytes equal after an
  MCAP round trip (gateway.recording.McapLog + reader.iter_frames);
- each problem is counted by kind in the final /gateway/stats record (`errors`, `unknown_ids`, `clashes`);
- no /apu/health event raises an engine fault (a raised fault other than sensor_fault), and the health
  state never becomes CAUTION or WARNING: bad data may lead to SENSOR_FAULT or COMM_FAULT only.
"""

from __future__ import annotations

import copy
import os
import math
import tempfile
from collections import Counter
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from gateway.codec.e2e import crc8h2f, protect
from gateway.contract import ECU_MESSAGES, e2e_data_id
from gateway.pipeline import CollectingSink
from test_reliability_helpers import (CFG_TYPE, DB, GW_IDS, MSG, engine_faults, feed, raised, frame_key, healthy_frames,
                                      mcap_round_trip, new_pipeline, steady_frames)

ENGINE_STATES = {"CAUTION", "WARNING"}
# APUGW_RELIABILITY_SCALE=10 runs ten times as many hypothesis examples (a longer hunt; default keeps the
# file at about 45 s on 2 cores)
SCALE = float(os.environ.get("APUGW_RELIABILITY_SCALE", "1"))


def n(examples: int) -> int:
    return max(1, int(examples * SCALE))
WARM_S = 6.0           # past the diagnoser's warm-up (signature.warmup_s = 5 s): a fault could be raised
TAIL_S = 1.0           # healthy traffic after the warm-up into which bad frames are spliced
DBC_IDS = {(m.frame_id, m.is_extended_frame) for m in DB.messages}
BY_ID = {m.frame_id: m for m in DB.messages if not m.is_extended_frame}
MEASURED_SIGNALS = {"APU_EngineData1": ("RotorSpeed", "EGT", "FuelFlow"),
                    "APU_EngineData2": ("OilPressure", "OilTemp", "Vibration"),
                    "APU_Ambient": ("InletTemp", "AmbientPressure"),
                    "APU_Control": ("SpeedSetpoint", "FuelCommand", "GeneratorLoad", "BleedDemand")}

_ALL = steady_frames(WARM_S + 3.0, seed=7)
_WARM = [f for f in _ALL if f.timestamp < _ALL[0].timestamp + WARM_S]
LONG = _ALL[len(_WARM):]                        # 3 s of healthy traffic after the warm-up
TAIL = [f for f in LONG if f.timestamp < LONG[0].timestamp + TAIL_S]
_WARMED = None


def warmed_pipeline(sink=None):
    """A copy of one pipeline fed WARM_S of healthy traffic, with a fresh sink."""
    global _WARMED
    if _WARMED is None:
        p = new_pipeline(CollectingSink(keep_frames=False))
        for f in _WARM:
            p.on_frame(f)
        assert p.health_state == "NORMAL" and not engine_faults(p.sink.records.get("/apu/health", []))
        p.sink = CollectingSink(keep_frames=False, topics=set())   # nothing of the warm-up is copied
        _WARMED = p
    w = _WARMED
    enc = copy.copy(w.encoder)                 # shares the cantools packers; its rolling counters are copied
    enc.counters = dict(w.encoder.counters)
    # the DBC, the decoder (stateless) and the config are shared: deep-copying them costs 8 ms a copy
    memo = {id(w.db): w.db, id(w.decoder): w.decoder, id(w.config): w.config, id(w.encoder): enc}
    p = copy.deepcopy(w, memo)
    p.sink = sink if sink is not None else CollectingSink()
    p._register_channels()
    return p


# ----------------------------------------------------------------------------- frame surgery

def clone(m: can.Message, **kw) -> can.Message:
    d = dict(timestamp=m.timestamp, arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id,
             is_remote_frame=m.is_remote_frame, is_error_frame=m.is_error_frame, is_fd=m.is_fd,
             bitrate_switch=m.bitrate_switch, data=bytes(m.data), is_rx=True, channel=m.channel)
    d.update(kw)
    if "data" in kw and "dlc" not in kw:
        d["dlc"] = len(d["data"])
    return can.Message(**d, check=False)


def ecu_name(m: can.Message) -> str | None:
    if m.is_extended_id or m.is_remote_frame or m.is_error_frame:
        return None
    d = BY_ID.get(m.arbitration_id)
    return d.name if d is not None and d.name in ECU_MESSAGES else None


def set_raw(payload: bytes, name: str, signal: str, raw: int) -> bytes:
    """Write a raw value into a signal's bits and re-protect (valid CRC, same counter)."""
    s = MSG[name].get_signal_by_name(signal)
    v = int.from_bytes(payload, "little")
    mask = ((1 << s.length) - 1) << s.start
    v = (v & ~mask) | ((raw << s.start) & mask)
    p = bytearray(v.to_bytes(8, "little"))
    protect(p, e2e_data_id(MSG[name]), p[1] & 0x0F)
    return bytes(p)


def with_counter(payload: bytes, name: str, counter: int) -> bytes:
    p = bytearray(payload)
    protect(p, e2e_data_id(MSG[name]), counter)
    return bytes(p)


def out_of_range_raw(name: str, signal: str) -> int | None:
    """A raw value above the DBC maximum that is not the 'not available' pattern, if there is one."""
    s = MSG[name].get_signal_by_name(signal)
    top = (1 << s.length) - 2
    raw_max = math.floor((s.maximum - s.offset) / s.scale + 1e-9)
    return top if top > raw_max else None


# ----------------------------------------------------------------------------- mutations
# Each mutation is applied to one ECU frame of the tail (its index), and says which counters in the
# final stats it must have raised at least by one.

def _unknown_id(m, r):
    while True:
        fid = r(st.integers(0, 0x7FF))
        if (fid, False) not in DBC_IDS:
            break
    data = r(st.binary(max_size=8))
    return [m, clone(m, arbitration_id=fid, data=data, timestamp=m.timestamp + 0.0001)], {"unknown_ids": 1,
                                                                                           "unknown_id": 1}


def _unknown_ext(m, r):
    while True:
        fid = r(st.integers(0, 0x1FFFFFFF))
        if (fid, True) not in DBC_IDS:
            break
    return [m, clone(m, arbitration_id=fid, is_extended_id=True, data=r(st.binary(max_size=8)))], \
        {"unknown_ids": 1}


def _dlc(m, r):
    n = r(st.sampled_from([0, 1, 2, 3, 4, 5, 6, 7, 12, 16, 64]))
    data = bytes(m.data[:n]) if n <= 8 else bytes(m.data) + r(st.binary(min_size=n - 8, max_size=n - 8))
    return [clone(m, data=data, is_fd=n > 8)], ({"dlc": 1} if n <= 8 else {"fd_unexpected": 1})


def _remote(m, r):
    return [m, clone(m, is_remote_frame=True, data=b"", dlc=8)], {"remote_frame": 1}


def _error(m, r):
    return [m, clone(m, is_error_frame=True, data=b"\x00" * 8)], {"error_frame": 1}


def _fd(m, r):
    return [clone(m, is_fd=True, bitrate_switch=r(st.booleans()))], {"fd_unexpected": 1}


def _crc(m, r):
    p = bytearray(m.data)
    i = r(st.integers(0, 7))
    p[i] ^= 1 << r(st.integers(0, 7))
    return [clone(m, data=bytes(p))], {"crc": 1}


def _crc_garbage(m, r):
    p = r(st.binary(min_size=8, max_size=8))
    name = ecu_name(m)
    if p[0] == crc8h2f(p[1:], e2e_data_id(MSG[name])):
        p = bytes([p[0] ^ 1]) + p[1:]
    return [clone(m, data=p)], {"crc": 1}


def _counter_jump(m, r):
    j = r(st.integers(2, 14))
    name = ecu_name(m)
    return [clone(m, data=with_counter(m.data, name, (m.data[1] & 0x0F) + j - 1))], {"counter_lost": 1}


def _counter_repeat(m, r):
    n = r(st.integers(1, 3))
    return [m] + [clone(m) for _ in range(n)], {"counter_repeat": n}


def _counter_back(m, r):
    name = ecu_name(m)
    return [clone(m, data=with_counter(m.data, name, (m.data[1] & 0x0F) - 2))], {"counter_order": 1}


def _not_available(m, r):
    name = ecu_name(m)
    sig = r(st.sampled_from(MEASURED_SIGNALS[name]))
    length = MSG[name].get_signal_by_name(sig).length
    return [clone(m, data=set_raw(m.data, name, sig, (1 << length) - 1))], {"not_available": 1}


def _out_of_range(m, r):
    name = ecu_name(m)
    sigs = [s for s in MEASURED_SIGNALS[name] if out_of_range_raw(name, s) is not None]
    if not sigs:
        return [m], {}
    sig = r(st.sampled_from(sigs))
    s = MSG[name].get_signal_by_name(sig)
    raw_max = math.floor((s.maximum - s.offset) / s.scale + 1e-9)
    raw = r(st.integers(raw_max + 1, (1 << s.length) - 2))
    return [clone(m, data=set_raw(m.data, name, sig, raw))], {"out_of_range": 1}


def _ts_back(m, r):
    d = r(st.floats(0.05, 1000.0))      # after 1970 (negative ones: a named case below)
    return [clone(m, timestamp=m.timestamp - d)], {"timestamp_backwards": 1}


def _ts_weird(m, r):
    t = r(st.sampled_from([math.nan, math.inf, -math.inf, 0.0, 1e-9]))
    return [clone(m, timestamp=t)], {}


def _duplicate_later(m, r):
    # the same frame again a little later (a retransmission): a repeated counter
    return [m, clone(m, timestamp=m.timestamp + 0.0005)], {"counter_repeat": 1}


def _clash(m, r):
    fid, ext = r(st.sampled_from(sorted(GW_IDS)))
    return [m, clone(m, arbitration_id=fid, is_extended_id=ext, data=r(st.binary(min_size=8, max_size=8)))], \
        {"clashes": 1}


def _burst(m, r):
    n = r(st.integers(10, 200))
    ids = [i for i in range(0x600, 0x640) if (i, False) not in DBC_IDS]
    fid = r(st.sampled_from(ids))
    return [m] + [clone(m, arbitration_id=fid, data=bytes([k & 0xFF] * 8), timestamp=m.timestamp + k * 1e-6)
                  for k in range(n)], {"unknown_ids": n}


def _arbitrary(m, r):
    data = r(st.binary(max_size=64))
    fd = len(data) > 8 or r(st.booleans())
    ext = r(st.booleans())
    fid = r(st.integers(0, 0x1FFFFFFF if ext else 0x7FF))
    return [m, clone(m, arbitration_id=fid, is_extended_id=ext, data=data, is_fd=fd,
                     is_remote_frame=r(st.booleans()), is_error_frame=r(st.booleans()),
                     timestamp=m.timestamp + r(st.floats(-0.1, 0.1)))], {}


MUTATIONS = {
    "unknown_id": _unknown_id, "unknown_ext": _unknown_ext, "dlc": _dlc, "remote": _remote, "error": _error,
    "fd": _fd, "crc": _crc, "crc_garbage": _crc_garbage, "counter_jump": _counter_jump,
    "counter_repeat": _counter_repeat, "counter_back": _counter_back, "not_available": _not_available,
    "out_of_range": _out_of_range, "ts_back": _ts_back, "ts_weird": _ts_weird,
    "duplicate_later": _duplicate_later, "clash": _clash, "burst": _burst, "arbitrary": _arbitrary,
}
ECU_POSITIONS = [i for i, f in enumerate(TAIL) if ecu_name(f) is not None]
SEQ = {}                    # TAIL index -> (message, its index in that message's sequence)
for _i in ECU_POSITIONS:
    _n = ecu_name(TAIL[_i])
    SEQ[_i] = (_n, sum(1 for j in ECU_POSITIONS if j < _i and ecu_name(TAIL[j]) == _n))


class Case(tuple):
    """(frames, expected minimum counts, kinds), with a short repr (hypothesis prints failing cases)."""

    def __new__(cls, frames, want, kinds):
        return super().__new__(cls, (frames, want, kinds))

    def __repr__(self):
        return f"Case(kinds={self[2]}, frames={len(self[0])}, want={dict(self[1])})"


@st.composite
def spliced(draw, kinds=tuple(MUTATIONS), max_bad: int = 3):
    """(frames, expected minimum counts, kinds used): TAIL with 1..max_bad bad frames spliced in."""
    chosen = draw(st.lists(st.sampled_from(kinds), min_size=1, max_size=max_bad))
    # distinct ECU frames at least 8 frames apart so the expectations of two mutations do not mix
    slots = draw(st.lists(st.integers(0, len(ECU_POSITIONS) // 8 - 1), min_size=len(chosen),
                          max_size=len(chosen), unique=True))
    at = {ECU_POSITIONS[s * 8 + draw(st.integers(0, 3))]: k for s, k in zip(slots, chosen)}
    # nor two neighbours in one message's sequence (a jump then the next frame would read as in sequence)
    seq = sorted(SEQ[i] for i in at)
    assume(all(a[0] != b[0] or b[1] - a[1] > 2 for a, b in zip(seq, seq[1:])))
    frames, want = [], Counter()
    for i, f in enumerate(TAIL):
        kind = at.get(i)
        if kind is None:
            frames.append(f)
            continue
        new, expect = MUTATIONS[kind](f, draw)
        frames.extend(new)
        want.update(expect)
    return Case(frames, want, chosen)


def counted(stats: dict) -> Counter:
    c = Counter(stats["errors"])
    c["unknown_ids"] = stats["unknown_ids"]
    c["clashes"] = stats["clashes"]
    return c


def assert_no_engine_fault(health: list[dict]) -> None:
    bad = engine_faults(health)
    assert not bad, f"bad data reported as an engine fault: {bad[:3]}"
    states = {h["health_state"] for h in health}
    assert not states & ENGINE_STATES, f"bad data drove the health state to {states & ENGINE_STATES}"


# ----------------------------------------------------------------------------- property tests

@settings(max_examples=n(1200), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=spliced())
def test_spliced_bad_frames_are_kept_counted_and_never_an_engine_fault(case):
    frames, want, kinds = case
    p = warmed_pipeline()
    feed(p, frames)                                       # must not raise
    sink = p.sink
    rx = [m for m, d in sink.frames if d == "rx"]
    assert len(rx) == len(frames) and all(a is b for a, b in zip(rx, frames)), "a fed frame is not in /can/frames"
    got = counted(sink.records["/gateway/stats"][-1])
    for kind, n in want.items():
        assert got[kind] >= n, f"{kinds}: {kind} counted {got[kind]}, expected at least {n}; stats {dict(got)}"
    assert sink.records["/gateway/stats"][-1]["frames_rx"] == len(_WARM) + len(frames)
    assert_no_engine_fault(sink.records.get("/apu/health", []))


@settings(max_examples=n(500), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frames=st.lists(st.builds(
    lambda fid, ext, data, fd, rtr, err, dt: can.Message(
        timestamp=1000.0 + dt, arbitration_id=fid & (0x1FFFFFFF if ext else 0x7FF), is_extended_id=ext,
        data=data, is_fd=fd or len(data) > 8, is_remote_frame=rtr, is_error_frame=err, check=False),
    st.one_of(st.sampled_from(sorted({i for i, _ in DBC_IDS})), st.integers(0, 0x1FFFFFFF)), st.booleans(),
    st.binary(max_size=64), st.booleans(), st.booleans(), st.booleans(),
    st.floats(-10, 10, allow_nan=False)), max_size=40))
def test_arbitrary_frames_on_a_fresh_pipeline_never_raise_and_are_all_kept(frames):
    p = new_pipeline()
    feed(p, frames)
    rx = [m for m, d in p.sink.frames if d == "rx"]
    assert rx == frames
    st_ = p.sink.records["/gateway/stats"][-1] if frames else None
    if st_ is not None:
        assert st_["frames_rx"] == len(frames)
    assert_no_engine_fault(p.sink.records.get("/apu/health", []))


@settings(max_examples=n(100), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=spliced(max_bad=4))
def test_spliced_bad_frames_survive_an_mcap_round_trip(case):
    frames, want, kinds = case
    with tempfile.TemporaryDirectory() as d:
        from gateway.recording import McapLog
        from gateway.recording.reader import iter_frames, iter_json
        path = Path(d) / "x.mcap"
        with McapLog(path) as log:
            p = warmed_pipeline(log)
            feed(p, frames)
        problems: list = []
        rx = [m for m, direction in iter_frames(path, problems) if direction == "rx"]
        stats = list(iter_json(path, "/gateway/stats", problems))
        health = list(iter_json(path, "/apu/health", problems))
    assert not problems
    assert len(rx) == len(frames)
    for a, b in zip(frames, rx):
        assert frame_key(a) == frame_key(b)
        if math.isfinite(a.timestamp):
            assert b.timestamp == a.timestamp
    got = counted(stats[-1])
    for kind, n in want.items():
        assert got[kind] >= n, (kinds, kind, dict(got))
    assert_no_engine_fault(health)


# ----------------------------------------------------------------------------- named cases

def run_tail(frames, sink=None):
    p = warmed_pipeline(sink)
    tx = feed(p, frames)
    return p, tx


def stats_of(p) -> dict:
    return p.sink.records["/gateway/stats"][-1]


def health_of(p) -> list[dict]:
    return p.sink.records.get("/apu/health", [])


def _ecu(i: int, name: str | None = None) -> int:
    """Index in TAIL of the i-th ECU frame (of `name`)."""
    idx = [k for k in ECU_POSITIONS if name is None or ecu_name(TAIL[k]) == name]
    return idx[i]


def test_healthy_tail_has_no_error_at_all():
    p, _ = run_tail(TAIL)
    s = stats_of(p)
    assert s["errors"] == {} and s["unknown_ids"] == 0 and s["clashes"] == 0
    assert p.health_state == "NORMAL"


def test_unknown_ids_are_counted_exactly_and_kept():
    extra = [can.Message(timestamp=TAIL[0].timestamp + k * 1e-3, arbitration_id=0x7A0 + (k % 5), data=b"\x01" * 8,
                         check=False) for k in range(37)]
    extra += [can.Message(timestamp=TAIL[0].timestamp + k * 1e-3, arbitration_id=0x18FF0000 + k,
                          is_extended_id=True, data=b"", check=False) for k in range(5)]
    frames = sorted(TAIL + extra, key=lambda m: m.timestamp)
    p, _ = run_tail(frames)
    s = stats_of(p)
    assert s["unknown_ids"] == 42 and s["errors"] == {"unknown_id": 42}
    assert p.health_state == "NORMAL"


@pytest.mark.parametrize("n", [0, 1, 7, 9, 12, 64])
def test_wrong_dlc_is_counted_and_the_next_frame_is_used(n):
    i = _ecu(20, "APU_EngineData1")
    m = TAIL[i]
    data = bytes(m.data[:n]) if n <= 8 else bytes(m.data) + bytes(n - 8)
    frames = TAIL[:i] + [clone(m, data=data, is_fd=n > 8)] + TAIL[i + 1:]
    p, _ = run_tail(frames)
    s = stats_of(p)
    if n <= 8:
        assert s["errors"]["dlc"] == 1
    else:
        assert s["errors"]["fd_unexpected"] == 1
    assert s["errors"]["counter_lost"] == 1     # the next frame's counter shows the one missing
    assert set(s["errors"]) <= {"dlc", "fd_unexpected", "counter_lost"}
    assert p.health_state == "NORMAL"


def test_remote_and_error_frames_are_counted_by_kind():
    t0 = TAIL[0].timestamp
    extra = [can.Message(timestamp=t0 + 0.0101 * k, arbitration_id=0x140, is_remote_frame=True, dlc=8, check=False)
             for k in range(3)]
    extra += [can.Message(timestamp=t0 + 0.0203 * k, arbitration_id=0x20000004, is_error_frame=True,
                          data=bytes(8), check=False) for k in range(4)]
    frames = sorted(TAIL + extra, key=lambda m: m.timestamp)
    p, _ = run_tail(frames)
    s = stats_of(p)
    assert s["errors"] == {"remote_frame": 3, "error_frame": 4}
    assert p.health_state == "NORMAL"


def test_fd_frames_on_ecu_ids_are_counted_and_not_decoded():
    i = _ecu(30, "APU_EngineData2")
    m = TAIL[i]
    fake = set_raw(m.data, "APU_EngineData2", "OilPressure", 5)   # 0.5 kPa: an engine fault if used
    frames = TAIL[:i] + [clone(m, data=fake, is_fd=True, bitrate_switch=True)] + TAIL[i + 1:]
    p, _ = run_tail(frames)
    s = stats_of(p)
    assert s["errors"]["fd_unexpected"] == 1
    assert p.health_state == "NORMAL"


def test_crc_failure_drops_the_values_it_carried():
    # a frame with an implausible value and a broken CRC: the value must never reach the filter
    i = _ecu(25, "APU_EngineData1")
    m = TAIL[i]
    bad = bytearray(set_raw(m.data, "APU_EngineData1", "EGT", 12000))  # 1200 K: way over the running limit
    bad[0] ^= 0xFF
    frames = TAIL[:i] + [clone(m, data=bytes(bad))] + TAIL[i + 1:]
    p, _ = run_tail(frames)
    s = stats_of(p)
    assert s["errors"]["crc"] == 1
    meas = p.sink.records["/apu/measurement"]
    assert max(r["egt"] for r in meas if r["egt"] is not None) < 800
    assert p.health_state == "NORMAL"


def test_counters_that_jump_repeat_and_run_backwards_are_told_apart():
    idx = [_ecu(k, "APU_EngineData1") for k in (10, 30, 50)]
    frames = list(TAIL)
    m = frames[idx[0]]
    frames[idx[0]] = clone(m, data=with_counter(m.data, "APU_EngineData1", (m.data[1] & 0xF) + 5))   # jump
    m = frames[idx[1]]
    frames[idx[1]] = clone(m, data=with_counter(m.data, "APU_EngineData1", (m.data[1] & 0xF) - 2))   # back by one
    frames.insert(idx[2] + 1, clone(frames[idx[2]]))                                                  # repeat
    p, _ = run_tail(frames)
    e = stats_of(p)["errors"]
    # jump: this frame lost 5, the next one reads as out of order (15) -> lost counts come from
    # both jumps and from the frame after the backwards one
    assert e["counter_repeat"] == 1
    assert e["counter_order"] >= 1
    assert e["counter_lost"] >= 1
    assert p.health_state == "NORMAL"


def test_a_stuck_counter_is_comm_fault_not_an_engine_fault():
    # EngineData1 repeats its last frame (counter and data) for 0.3 s: a frozen ECU
    i = _ecu(20, "APU_EngineData1")
    frozen = TAIL[i]
    frames = []
    for k, f in enumerate(TAIL):
        if ecu_name(f) == "APU_EngineData1" and i <= k < i + 60:
            frames.append(clone(frozen, timestamp=f.timestamp))
        else:
            frames.append(f)
    p, _ = run_tail(frames)
    h = health_of(p)
    assert "COMM_FAULT" in {r["health_state"] for r in h}
    assert stats_of(p)["errors"]["counter_repeat"] >= 5
    assert_no_engine_fault(h)
    ev = [e for e in p.sink.records["/gateway/events"] if e["kind"] == "comm_fault"]
    assert ev and "rolling counter stuck: APU_EngineData1" in ev[0]["text"]


@pytest.mark.parametrize("signal", ["RotorSpeed", "EGT", "FuelFlow"])
def test_not_available_values_are_counted_left_out_and_lead_to_sensor_fault_at_most(signal):
    frames = []
    for f in LONG:
        if ecu_name(f) == "APU_EngineData1" and f.timestamp > LONG[0].timestamp + 0.1:
            f = clone(f, data=set_raw(f.data, "APU_EngineData1", signal, 0xFFFF))
        frames.append(f)
    p, _ = run_tail(frames)
    s = stats_of(p)
    n_na = sum(1 for f in frames if ecu_name(f) == "APU_EngineData1" and f.timestamp > LONG[0].timestamp + 0.1)
    assert s["errors"]["not_available"] == n_na
    h = health_of(p)
    assert_no_engine_fault(h)
    col = {"RotorSpeed": "rotor_speed", "EGT": "egt", "FuelFlow": "fuel_flow"}[signal]
    late = [r for r in p.sink.records["/apu/measurement"] if r["t"] > LONG[0].timestamp + 0.2]
    assert late and all(r[col] is None for r in late), "a not-available value was passed on"
    # invalid for > signature.invalid_timeout_s (1 s) while the ECU talks: a data-quality problem
    assert p.health_state in ("NORMAL", "SENSOR_FAULT")


@pytest.mark.parametrize("name,signal", [("APU_EngineData1", "RotorSpeed"), ("APU_EngineData1", "EGT"),
                                         ("APU_EngineData2", "OilTemp"), ("APU_Control", "FuelCommand")])
def test_out_of_range_values_are_counted_and_left_out(name, signal):
    raw = out_of_range_raw(name, signal)
    i = _ecu(2, name)
    frames = TAIL[:i] + [clone(TAIL[i], data=set_raw(TAIL[i].data, name, signal, raw))] + TAIL[i + 1:]
    p, _ = run_tail(frames)
    assert stats_of(p)["errors"] == {"out_of_range": 1}
    assert_no_engine_fault(health_of(p))
    assert p.health_state == "NORMAL"


def test_timestamps_that_go_backwards_are_counted_and_change_nothing():
    frames = list(TAIL)
    for k in (40, 80, 120):
        frames[k] = clone(frames[k], timestamp=frames[k].timestamp - 3600.0)
    p, _ = run_tail(frames)
    s = stats_of(p)
    assert s["errors"]["timestamp_backwards"] == 3
    assert p.health_state == "NORMAL"
    ts = [r["t"] for r in p.sink.records["/apu/measurement"]]
    assert ts == sorted(ts), "a vector was stamped with a backwards time"


def test_a_gap_in_traffic_is_comm_fault_then_back_to_normal():
    # the ECU's traffic stops for 3 s (timestamps jump), then resumes
    cut = len(LONG) // 6
    frames = LONG[:cut] + [clone(f, timestamp=f.timestamp + 3.0) for f in LONG[cut:]]
    p, _ = run_tail(frames)
    h = health_of(p)
    assert_no_engine_fault(h)
    states = [r["health_state"] for r in h]
    assert "COMM_FAULT" in states and states[-1] == "NORMAL"
    kinds = [e["kind"] for e in p.sink.records["/gateway/events"]]
    assert "comm_fault" in kinds and kinds[-1] == "comm_ok"


def test_one_frame_with_a_bogus_future_timestamp_does_not_stall_diagnosis():
    k = 30
    frames = list(LONG)
    frames[k] = clone(frames[k], timestamp=frames[k].timestamp + 3600.0)   # one corrupted timestamp
    p, _ = run_tail(frames)
    assert_no_engine_fault(health_of(p))
    assert p.health_state == "NORMAL"     # was a bug: stuck in COMM_FAULT for the hour
    assert p.stats.vectors > 100
    assert stats_of(p)["errors"].get("timestamp_jump", 0) >= 1   # counted by kind


def test_nan_and_infinite_timestamps_never_raise_and_are_kept():
    frames = list(TAIL)
    for k, t in ((10, math.nan), (50, math.inf), (90, -math.inf)):
        frames[k] = clone(frames[k], timestamp=t)
    p, _ = run_tail(frames)
    rx = [m for m, d in p.sink.frames if d == "rx"]
    assert rx == frames
    assert_no_engine_fault(health_of(p))


def test_nan_timestamps_round_trip_through_mcap():
    frames = list(TAIL[:60])
    frames[10] = clone(frames[10], timestamp=math.nan)
    p, rx, tx, stats, health, events, problems = mcap_round_trip(frames)
    assert not problems and len(rx) == len(frames)
    assert [frame_key(m) for m in rx] == [frame_key(m) for m in frames]


@pytest.mark.parametrize("t", [-1.0, -1e9, 2e10])
def test_a_timestamp_outside_the_mcap_range_does_not_break_the_log(tmp_path, t):
    frames = list(TAIL[:40])
    frames[10] = clone(frames[10], timestamp=t)
    p, rx, tx, stats, health, events, problems = mcap_round_trip(frames, tmp_path)
    assert not problems and len(rx) == len(frames)


def test_duplicated_frames_are_counted_as_repeats_and_not_used_twice():
    frames = []
    dup = 0
    for f in TAIL:
        frames.append(f)
        if ecu_name(f) == "APU_EngineData2":
            frames.append(clone(f, timestamp=f.timestamp + 0.0002))
            dup += 1
    p, _ = run_tail(frames)
    s = stats_of(p)
    assert s["errors"] == {"counter_repeat": dup}
    assert p.health_state == "NORMAL"
    # a duplicate is not a stuck ECU (the next frame moves on)
    assert "COMM_FAULT" not in {r["health_state"] for r in health_of(p)}


def test_reordered_frames_are_counted_and_never_step_time_backwards():
    frames = list(TAIL)
    a = _ecu(10, "APU_EngineData1")
    b = _ecu(11, "APU_EngineData1")
    frames[a], frames[b] = frames[b], frames[a]
    p, _ = run_tail(frames)
    e = stats_of(p)["errors"]
    # ED1(k+1) arrives first: every frame stamped between the two is now 'backwards' as well
    assert e["counter_order"] == 1 and e["counter_lost"] == 2 and e["timestamp_backwards"] >= 1
    ts = [r["t"] for r in p.sink.records["/apu/measurement"]]
    assert ts == sorted(ts)
    assert p.health_state == "NORMAL"


def test_a_burst_of_unrelated_frames_is_kept_and_counted():
    t = TAIL[100].timestamp + 0.0001
    burst = [can.Message(timestamp=t + k * 1e-7, arbitration_id=0x700 + k % 16, data=bytes([k % 256]) * 8,
                         check=False) for k in range(5000)]
    frames = TAIL[:101] + burst + TAIL[101:]
    p, _ = run_tail(frames)
    s = stats_of(p)
    assert s["unknown_ids"] == 5000 and s["frames_rx"] == len(_WARM) + len(frames)
    assert p.health_state == "NORMAL"


def test_a_burst_of_ecu_frames_all_at_one_timestamp():
    # a buffered interface delivering 0.5 s of ECU traffic at once (same host timestamp)
    t = TAIL[60].timestamp
    frames = TAIL[:60] + [clone(f, timestamp=t) for f in TAIL[60:150]] + TAIL[150:]
    p, _ = run_tail(frames)
    assert_no_engine_fault(health_of(p))
    assert stats_of(p)["frames_rx"] == len(_WARM) + len(frames)


def test_frames_on_the_gateways_own_ids_are_clashes_and_never_change_what_it_sends():
    spoof = []
    t0 = TAIL[0].timestamp
    ids = sorted(GW_IDS) * 3
    gap = min(7, (len(TAIL) - 11) // len(ids))   # every spoof within TAIL, however many ids the DBC gives
    for k, (fid, ext) in enumerate(ids):
        # a spoofed GW_HealthStatus / DM1 etc. claiming an alarm, timestamped exactly on an ECU frame so
        # the gateway's frame clock sees the same instants as without the spoofed frames
        t = TAIL[10 + gap * k].timestamp
        spoof.append((10 + gap * k, can.Message(timestamp=t, arbitration_id=fid, is_extended_id=ext,
                                              data=bytes([0xFF, 0x13, 3, 3, 0x55, 0x55, 0xAA, 0xAA]),
                                              check=False)))
    frames = list(TAIL)
    for i, m in sorted(spoof, reverse=True):
        frames.insert(i + 1, m)
    clean, tx_clean = run_tail(TAIL)
    dirty, tx_dirty = run_tail(frames)
    assert dirty.stats.clashes == len(spoof) == stats_of(dirty)["clashes"]
    assert stats_of(dirty)["errors"] == {}
    ev = [e for e in dirty.sink.records["/gateway/events"] if e["kind"] == "id_clash"]
    assert len(ev) == len(spoof)
    hb = DB.get_message_by_name("GW_Heartbeat").frame_id

    def sent(tx):
        return [(m.arbitration_id, bytes(m.data), round(m.timestamp, 6)) for m in tx if m.arbitration_id != hb]
    assert sent(tx_dirty) == sent(tx_clean), "frames from another node on the gateway's ids changed its output"
    assert clean.health_state == dirty.health_state == "NORMAL"


@st.composite
def every_kind(draw):
    """TAIL with one bad frame of every kind (in a random order), 8 ECU frames apart."""
    kinds = draw(st.permutations([k for k in MUTATIONS]))
    frames, want = [], Counter()
    plan = dict(zip(ECU_POSITIONS[20::8], kinds))   # past the first frame of every message
    assert len(plan) == len(kinds)
    for i, f in enumerate(TAIL):
        if i in plan:
            new, expect = MUTATIONS[plan[i]](f, draw)
            frames.extend(new)
            want.update(expect)
        else:
            frames.append(f)
    return Case(frames, want, kinds)


@settings(max_examples=n(10), deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture])
@given(case=every_kind())
def test_every_kind_at_once_round_trips_through_mcap(case, tmp_path):
    """One stream with every kind of bad frame, logged to MCAP and read back: count and bytes equal."""
    frames, want, _ = case
    p, rx, tx, stats, health, events, problems = mcap_round_trip(frames, tmp_path)
    assert not problems
    assert len(rx) == len(frames)
    assert Counter(frame_key(m) for m in rx) == Counter(frame_key(m) for m in frames)
    assert len(tx) == p.stats.frames_tx
    got = counted(stats)
    for kind, n in want.items():
        assert got[kind] >= n, (kind, dict(got))
    assert stats["frames_rx"] == len(frames)
    assert_no_engine_fault(health)


def test_incomplete_ecu_traffic_from_the_start_is_comm_fault_and_never_normal():
    # only APU_EngineData1: Control and Ambient never arrive
    frames = [f for f in steady_frames(1.0, seed=2) if ecu_name(f) == "APU_EngineData1"]
    p = new_pipeline()
    tx = feed(p, frames)
    hs = DB.get_message_by_name("GW_HealthStatus")
    sent = [str(DB.decode_message(m.arbitration_id, m.data)["HealthState"]) for m in tx
            if m.arbitration_id == hs.frame_id]
    assert sent and set(sent) == {"COMM_FAULT"}, Counter(sent)
    assert {r["health_state"] for r in p.sink.records.get("/apu/health", [])} <= {"COMM_FAULT"}


# ----------------------------------------------------------------------------- the simulator's traffic

_SIM_CACHE: dict = {}


def sim_cycle(seed: int) -> tuple[list[can.Message], list[dict]]:
    """A healthy simulator cycle (start, run, shutdown; 40 s) and the engine faults a clean run raises."""
    if seed not in _SIM_CACHE:
        from sim.scenario import random_scenario, run_scenario
        frames = run_scenario(random_scenario(seed, duration_s=40.0)).frames
        p = new_pipeline(CollectingSink(keep_frames=False, topics={"/apu/health"}), CFG_TYPE)
        feed(p, frames)
        _SIM_CACHE[seed] = (frames, engine_faults(p.sink.records.get("/apu/health", [])))
    return _SIM_CACHE[seed]


@pytest.mark.skipif(not __import__("test_reliability_helpers").sim_available(), reason="sim.scenario not there")
@settings(max_examples=n(8), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.sampled_from([21, 22]), data=st.data())
def test_bad_frames_in_a_simulated_cycle_add_no_engine_fault(seed, data):
    """Bad frames spliced all through a realistic cycle (the simulator's start, run and shutdown):
    kept, counted, and no engine fault that the clean cycle does not raise too."""
    frames, clean_faults = sim_cycle(seed)
    ecu = [i for i, f in enumerate(frames) if ecu_name(f) is not None and i > 50]
    kinds = [k for k in MUTATIONS if k not in ("arbitrary",)]
    picks = sorted(data.draw(st.lists(st.sampled_from(ecu[::40]), min_size=5, max_size=30, unique=True)))
    plan = {i: data.draw(st.sampled_from(kinds)) for i in picks}
    out, want = [], Counter()
    for i, f in enumerate(frames):
        if i in plan:
            new, expect = MUTATIONS[plan[i]](f, data.draw)
            out.extend(new)
            want.update(expect)
        else:
            out.append(f)
    p = new_pipeline()
    feed(p, out)
    assert [m for m, d in p.sink.frames if d == "rx"] == out
    got = counted(p.sink.records["/gateway/stats"][-1])
    for kind, k in want.items():
        assert got[kind] >= k, (kind, dict(got))
    extra = [h["event"]["fault"] for h in engine_faults(p.sink.records.get("/apu/health", []))]
    assert set(extra) <= {h["event"]["fault"] for h in clean_faults}, f"bad frames raised {extra}"
    assert not {r["health_state"] for r in p.sink.records.get("/apu/health", [])} & ENGINE_STATES - \
        {r["health_state"] for r in clean_faults}


@pytest.mark.skipif(not __import__("test_reliability_helpers").sim_available(), reason="sim.scenario not there")
def test_a_fully_loaded_bus_changes_no_decision_and_loses_no_frame():
    """The replay benchmark's log: a faulty cycle's ECU traffic with other nodes' frames (ids outside
    the DBC, random payloads) filling the bus to 8,000 frames/s. The decisions equal those of the
    ECU's traffic alone, the fault is raised in both, and every frame is kept and counted."""
    from sim.scenario import Scenario, run_scenario, with_other_nodes
    ecu = run_scenario(Scenario(duration_s=80.0, seed=7, fault="oil_pressure_drop", onset_s=50.0,
                                    magnitude=80.0)).frames
    loaded = with_other_nodes(ecu, 8000.0, seed=3)
    n = len(loaded) - len(ecu)
    assert n > 70 * 7000                 # the bus is loaded

    def health(frames):
        p = new_pipeline(CollectingSink(topics={"/apu/health", "/gateway/stats"}), CFG_TYPE)
        feed(p, frames)
        return p.sink.records["/apu/health"], stats_of(p), [m for m, d in p.sink.frames if d == "rx"]

    alone, s_alone, _ = health(ecu)
    busy, s_busy, kept = health(loaded)
    assert raised(alone) and any(h["event"]["fault"] == "oil_pressure_drop" for h in raised(alone))
    assert busy == alone
    assert len(kept) == len(loaded) and all(a is b for a, b in zip(kept, loaded))
    assert s_busy["unknown_ids"] == n and s_busy["decoded"] == s_alone["decoded"]
