"""The decode path, E2E checks, assembly and the gateway's encoder, against cantools on the real DBC."""

import math

import numpy as np
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.assembly import Assembler
from gateway.records import MeasurementVector
from gateway.codec.decode import FastDecoder
from gateway.codec.e2e import CounterMonitor, crc8h2f, protect
from gateway.codec.encode import GatewayEncoder
from gateway.contract import ECU_MESSAGES, e2e_data_id, load_database

DB = load_database()
DEC = FastDecoder(DB)


def _frame(name, values, counter=0):
    m = DB.get_message_by_name(name)
    full = {s.name: 0 for s in m.signals}
    full.update(values)
    p = bytearray(m.encode(full, strict=False))
    protect(p, e2e_data_id(m), counter)
    return m, bytes(p)


@settings(max_examples=400, deadline=None)
@given(name=st.sampled_from(ECU_MESSAGES), payload=st.binary(min_size=8, max_size=8))
def test_fast_decoder_equals_cantools_on_any_payload(name, payload):
    m = DB.get_message_by_name(name)
    p = bytearray(payload)
    protect(p, e2e_data_id(m), p[1])
    got = DEC.decode(m.frame_id, False, bytes(p), 0.0)
    assert got.problem is None
    ref = m.decode(bytes(p), decode_choices=False)
    for sig in m.signals:
        v = got.values[sig.name]
        if v is None:  # only not-available or out-of-range values are withheld
            assert sig.name in got.invalid
            raw = (int.from_bytes(p, "little") >> sig.start) & ((1 << sig.length) - 1)
            if got.invalid[sig.name] == "not_available":
                assert raw == (1 << sig.length) - 1
            else:
                assert ref[sig.name] < sig.minimum or ref[sig.name] > sig.maximum
        else:
            assert v == pytest.approx(float(ref[sig.name]), abs=1e-9)


@settings(max_examples=300, deadline=None)
@given(payload=st.binary(min_size=1, max_size=8), data_id=st.integers(0, 255))
def test_crc_equals_cantools_profile2(payload, data_id):
    if len(payload) < 2:
        return
    assert crc8h2f(payload[1:], data_id) == compute_profile2_crc(payload, data_id)


def test_wrong_dlc_failed_crc_and_not_available_are_reported():
    m, p = _frame("APU_EngineData1", {"RotorSpeed": 50500, "EGT": 900, "FuelFlow": 120})
    assert DEC.decode(m.frame_id, False, p[:6], 0.0).problem == "dlc"
    bad = bytearray(p)
    bad[3] ^= 0x01
    assert DEC.decode(m.frame_id, False, bytes(bad), 0.0).problem == "crc"
    na = bytearray(p)
    na[2:4] = b"\xff\xff"
    protect(na, e2e_data_id(m), 0)
    d = DEC.decode(m.frame_id, False, bytes(na), 0.0)
    assert d.problem is None and d.values["RotorSpeed"] is None and d.invalid["RotorSpeed"] == "not_available"
    assert d.values["EGT"] == pytest.approx(900)
    assert DEC.decode(0x7FF, False, p, 0.0) is None  # unknown id


def test_counter_monitor_tells_lost_repeated_and_out_of_order():
    c = CounterMonitor()
    assert c.check("m", 3) is None
    assert c.check("m", 4) is None
    assert c.check("m", 7) == "counter_lost" and c.lost["m"] == 2
    assert c.check("m", 7) == "counter_repeat"
    assert c.check("m", 6) == "counter_order"
    assert c.check("m", 7) is None
    assert c.check("m", 0) == "counter_lost"  # wraps mod 16: 7 -> 0 skips 8 frames
    for _ in range(5):
        c.check("m", 0)
    assert c.stuck("m", 5)


def _decoded(name, values, t, counter=0):
    m, p = _frame(name, values, counter)
    return DEC.decode(m.frame_id, False, p, t)


def test_assembler_steps_on_frame_time_and_marks_stale_channels():
    a = Assembler(DB, step_s=0.02, stale_factor=2.5)
    v = None
    t = 0.0
    vectors = []
    for k in range(10):
        t = k * 0.01
        v = a.add(_decoded("APU_EngineData1", {"RotorSpeed": 1000 + k, "EGT": 500, "FuelFlow": 10}, t, k))
        if v is not None:
            vectors.append(v)
        if k == 0:
            a.add(_decoded("APU_EngineData2", {"OilPressure": 300, "OilTemp": 50, "Vibration": 1}, t))
    # a vector every 20 ms of frame time, stamped with the frame's time
    assert [round(x.t, 3) for x in vectors] == [0.0, 0.02, 0.04, 0.06, 0.08]
    first, last = vectors[1], vectors[-1]  # vectors[0] came before EngineData2 arrived
    assert first.valid[2] and first.y[2] == pytest.approx(300)
    # EngineData2 (20 ms cycle) last seen at t=0: stale after 50 ms, left out, never zero
    assert not last.valid[2] and math.isnan(last.y[2])
    assert last.valid[0] and last.y[0] == pytest.approx(1008)
    # a late frame (timestamp before the clock) updates values but does not trigger a step
    assert a.add(_decoded("APU_EngineData1", {"RotorSpeed": 5, "EGT": 500, "FuelFlow": 10}, 0.05)) is None
    # plain values (floats and bools), the arrays only by conversion, with the same values
    for v in vectors:
        assert all(type(x) is float for x in v.y + v.u) and all(type(x) is bool for x in v.valid + v.u_valid)
        y, valid, u, u_valid = v.arrays()
        np.testing.assert_array_equal(y, np.array(v.y))
        assert valid.tolist() == list(v.valid) and u_valid.tolist() == list(v.u_valid)
        np.testing.assert_array_equal(u, np.array(v.u))
        again = MeasurementVector.from_arrays(v.t, y, valid, u, u_valid, v.aux)
        for a, b in zip(again.arrays(), v.arrays()):
            np.testing.assert_array_equal(a, b)                             # (NaN where NaN)
        assert (again.valid, again.u_valid, again.aux) == (v.valid, v.u_valid, v.aux)
    assert last.valid[2] is False and math.isnan(last.y[2])


def test_held_inputs_takes_each_valid_finite_input_and_keeps_the_last_of_the_others():
    from gateway.records import MeasurementVector
    y, valid = (1.0,) * 5, (True,) * 5
    full = MeasurementVector(0.0, y, valid, tuple(float(i) for i in range(8)), (True,) * 8)
    gaps = MeasurementVector(0.02, y, valid, (10.0, math.nan, 12.0, math.inf, 14.0, -math.inf, 16.0, 17.0),
                             (True, True, True, True, True, True, False, True))
    big = MeasurementVector(0.04, y, valid, (1e308,) * 8, (True,) * 8)   # the sum overflows
    start = [-1.0] * 9
    held = full.held_inputs(start)
    assert held == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, -1.0]          # a 9th entry is the holder's own
    assert start == [-1.0] * 9                                              # the caller's list is its own
    held2 = gaps.held_inputs(held)
    assert held2 == [10.0, 1.0, 12.0, 3.0, 14.0, 5.0, 6.0, 17.0, -1.0]     # NaN, inf, invalid: the last kept
    assert held == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, -1.0]
    assert big.held_inputs(held2) == [1e308] * 8 + [-1.0]
    arrays = MeasurementVector.from_arrays(0.06, np.ones(5), np.ones(5, bool), np.arange(8.0),
                                           np.array([True] * 7 + [False]))
    assert arrays.held_inputs([-1.0] * 8) == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, -1.0]
    kept = [-1.0] * 8                          # hold_inputs: the same, into one list the caller passes on
    arrays.hold_inputs(kept)
    assert kept == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, -1.0]


def test_a_vector_is_a_frozen_slotted_record_of_plain_values():
    import dataclasses
    from gateway.records import MeasurementVector
    m = MeasurementVector(1.0, (1.0,) * 5, (True,) * 5, (0.0,) * 8, (True,) * 8, {"oil_temp": 80.0})
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.t = 2.0
    with pytest.raises((AttributeError, TypeError)):
        m.cache = 1                            # slotted: nothing hidden can be stored on it
    assert not hasattr(m, "__dict__")
    assert dataclasses.replace(m, t=2.0).t == 2.0 and m.t == 1.0


def test_assembler_vector_uses_each_channel_while_younger_than_its_own_limit():
    """Frames of the four ECU messages at random rates, with gaps and invalidated values: every
    vector holds each channel's last value while it is younger than its message's limit (NaN and
    invalid after), whichever message is oldest."""
    from gateway.contract import INPUTS, MEASURED
    rng = np.random.default_rng(12)
    a = Assembler(DB, step_s=0.02, stale_factor=2.5)
    names = ("APU_EngineData1", "APU_EngineData2", "APU_Control", "APU_Ambient")
    full = {"APU_EngineData1": {"RotorSpeed": 40000, "EGT": 600, "FuelFlow": 90},
            "APU_EngineData2": {"OilPressure": 300, "OilTemp": 60, "Vibration": 2},
            "APU_Control": {"Mode": 4, "StarterOn": 0, "SpeedSetpoint": 50500, "FuelCommand": 55,
                            "GeneratorLoad": 40, "BleedDemand": 20},
            "APU_Ambient": {"InletTemp": 288, "AmbientPressure": 101}}
    seen: dict = {}                 # signal -> (time, value) of its last frame
    t, checked, fresh_all, some_stale = 0.0, 0, 0, 0
    for _ in range(4000):
        t += float(rng.uniform(0.0005, 0.012))
        name = names[int(rng.choice(4, p=[0.45, 0.3, 0.15, 0.1]))]
        f = _decoded(name, full[name], t)
        for sig, v in f.values.items():
            seen[sig] = (t, v)
        vec = a.add(f)
        if rng.random() < 0.03:                       # a later check failed: NaN until its next frame
            a.invalidate(name)
            for sig in f.values:
                seen[sig] = (seen[sig][0], None)
            assert vec is None or name != "APU_EngineData1" or math.isnan(a.vector(t).lists()[0][0])
            continue
        if vec is None:
            continue
        y, valid, u, u_valid = vec.lists()
        stale = False
        for table, got, ok in ((MEASURED, y, valid), (INPUTS, u, u_valid)):
            for (_, msg, sig, _), g, k in zip(table, got, ok):
                tm, v = seen.get(sig, (-math.inf, None))
                fresh = t - tm <= a.stale_s[msg]
                stale |= not fresh
                want = v if fresh and v is not None else None
                assert (g if k else None) == (None if want is None else pytest.approx(want)), (t, sig)
                assert k == (want is not None) and (k or math.isnan(g))
        checked += 1
        fresh_all += not stale
        some_stale += stale
    assert checked > 1000 and fresh_all > 100 and some_stale > 100


def test_a_vector_built_from_arrays_gives_the_same_lists():
    from gateway.records import MeasurementVector
    y = np.array([50500.0, np.nan, 420.0, 118.0, 3.0])
    u = np.arange(8, dtype=float)
    m = MeasurementVector.from_arrays(1.0, y, y == y, u, np.ones(8, int))
    yl, vl, ul, uvl = m.lists()
    assert vl == (True, False, True, True, True) and uvl == (True,) * 8
    assert yl[0] == 50500.0 and math.isnan(yl[1]) and list(ul) == u.tolist()
    back = m.arrays()
    np.testing.assert_array_equal(back[0], y) and np.testing.assert_array_equal(back[2], u)
    assert back[0] is not m.arrays()[0]     # a new array each time: no cache on the record


def test_encoder_frames_decode_with_cantools_and_pass_e2e():
    enc = GatewayEncoder(DB)
    frames = enc.fault_probabilities(1.0, np.array([0.7, 0.1, 0.05, 0.05, 0.04, 0.03, 0.02, 0.01]))
    frames += enc.estimates(1.0, {"rotor_speed": 50500.0, "egt": 905.5, "oil_pressure": 420.0,
                                  "fuel_flow": 118.2, "vibration": 3.3})
    frames.append(enc.health_status(1.0, "CAUTION", "oil_pressure_drop", 0.97, 1, True, True))
    frames.append(enc.heartbeat(1.0, "RUNNING", "OK", 70000, 3, 0))
    decoded = {}
    for f in frames:
        m = DB.get_message_by_frame_id(f.arbitration_id)
        assert f.data[0] == compute_profile2_crc(f.data, e2e_data_id(m))
        decoded.setdefault(m.name, {}).update(DB.decode_message(f.arbitration_id, f.data))
    assert decoded["GW_FaultProbabilities"]["P_healthy"] == pytest.approx(0.7, abs=2e-5)
    assert decoded["GW_FaultProbabilities"]["P_unknown"] == pytest.approx(0.01, abs=2e-5)
    assert decoded["GW_Estimates"]["EGTEst"] == pytest.approx(905.5, abs=0.05)
    assert decoded["GW_Estimates"]["VibrationEst"] == pytest.approx(3.3, abs=0.005)
    assert str(decoded["GW_HealthStatus"]["HealthState"]) == "CAUTION"
    assert str(decoded["GW_HealthStatus"]["MapHypothesis"]) == "oil_pressure_drop"
    assert decoded["GW_Heartbeat"]["RxFrameCount"] == 70000 & 0xFFFF
    # counters roll per message
    probs = [f for f in frames if f.arbitration_id == DB.get_message_by_name("GW_FaultProbabilities").frame_id]
    assert [f.data[1] & 0x0F for f in probs] == [0, 1, 2]


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_packer_equals_cantools_encode(data):
    from gateway.codec.encode import _Packer
    name = data.draw(st.sampled_from(["GW_HealthStatus", "GW_Heartbeat", "GW_FaultProbabilities", "GW_Estimates"]))
    m = DB.get_message_by_name(name)
    mux = {"GW_FaultProbabilities": ("ProbPage", 3), "GW_Estimates": ("EstPage", 2)}.get(name)
    values = {}
    page = data.draw(st.integers(0, mux[1] - 1)) if mux else None
    for s in m.signals:
        if mux and s.name == mux[0]:
            values[s.name] = page
            continue
        if s.multiplexer_ids and page not in s.multiplexer_ids:
            continue
        raw = data.draw(st.integers(round((s.minimum - s.offset) / s.scale), round((s.maximum - s.offset) / s.scale)))
        values[s.name] = raw * s.scale + s.offset
    ours = bytes(_Packer(m).pack(values))
    ref = m.encode(values, strict=False, padding=False)
    assert ours == ref


@settings(max_examples=300, deadline=None)
@given(payload=st.binary(min_size=8, max_size=8), data_id=st.integers(0, 255))
def test_crc_ok_fast_path_equals_cantools(payload, data_id):
    from gateway.codec.e2e import crc_ok
    good = bytes([compute_profile2_crc(payload, data_id)]) + payload[1:]
    assert crc_ok(good, data_id)
    assert not crc_ok(bytes([good[0] ^ 0x01]) + good[1:], data_id)
