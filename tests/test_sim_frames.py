"""The bench ECU's frames: DBC-encoded (strict decode), E2E-protected, on the DBC's cycle times,
reproducible byte for byte; jitter and drop do what they say; `apugw sim` writes files and checks options."""

from __future__ import annotations

from functools import lru_cache

import can
import numpy as np
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc

from gateway.cli import main
from gateway.codec.e2e import counter_gap, crc_ok
from gateway.contract import ECU_MESSAGES, cycle_time_s, e2e_data_id, load_database
from gateway.errors import UsageError
from sim.scenario import Scenario, random_scenario, run_scenario

DUR = 20.0


@lru_cache(maxsize=None)
def run(**kw):
    return run_scenario(Scenario(duration_s=DUR, **kw))


def by_id(frames):
    out: dict[int, list[can.Message]] = {}
    for f in frames:
        out.setdefault(f.arbitration_id, []).append(f)
    return out


def test_same_seed_same_frames_byte_for_byte_and_another_seed_differs():
    a = run_scenario(Scenario(duration_s=DUR, seed=4, fault="oil_pressure_drop", jitter_ms=0.5, drop_rate=0.01))
    b = run_scenario(Scenario(duration_s=DUR, seed=4, fault="oil_pressure_drop", jitter_ms=0.5, drop_rate=0.01))
    assert len(a.frames) == len(b.frames) > 0
    assert all(x.arbitration_id == y.arbitration_id and x.timestamp == y.timestamp and bytes(x.data) == bytes(y.data)
               for x, y in zip(a.frames, b.frames))
    assert a.truth == b.truth and a.labels == b.labels
    c = run(seed=5)
    assert [bytes(f.data) for f in c.frames[:200]] != [bytes(f.data) for f in run(seed=4).frames[:200]]


def test_frames_decode_strictly_pass_the_crc_and_count_on_the_dbc_cycle_times():
    check_frames(run(seed=1), DUR)


def check_frames(res, duration_s):
    """Every frame decodes strictly, re-encodes in range, passes its CRC and counter; each message on its
    DBC cycle time (a shared check: tests of other APU types use it too)."""
    db = load_database()
    ts = [f.timestamp for f in res.frames]
    assert ts == sorted(ts) and ts[0] == 0.0
    groups = by_id(res.frames)
    assert set(groups) == {db.get_message_by_name(n).frame_id for n in ECU_MESSAGES}
    for name in ECU_MESSAGES:
        m = db.get_message_by_name(name)
        frames = groups[m.frame_id]
        period = cycle_time_s(m)
        assert len(frames) == int(round(duration_s / period)) + 1
        assert np.allclose(np.diff([f.timestamp for f in frames]), period)
        did = e2e_data_id(m)
        prev = None
        for f in frames:
            data = bytes(f.data)
            m.decode(data, decode_choices=False, scaling=True)    # raises on anything out of the DBC
            assert m.encode(m.decode(data), strict=True) is not None  # in range for strict encoding too
            assert data[0] == compute_profile2_crc(data, did)
            assert crc_ok(data, did)
            c = data[1] & 0x0F
            if prev is not None:
                assert counter_gap(prev, c) == 0
            prev = c


def test_drop_rate_loses_frames_and_the_counters_show_it():
    full = run(seed=2)
    lossy = run(seed=2, drop_rate=0.2)
    ratio = len(lossy.frames) / len(full.frames)
    assert 0.75 < ratio < 0.85
    gaps = 0
    for frames in by_id(lossy.frames).values():
        for a, b in zip(frames, frames[1:]):
            gaps += counter_gap(a.data[1] & 0x0F, b.data[1] & 0x0F)
    assert gaps > 0.1 * len(full.frames)
    # every frame that arrives is one of the full run's frames (same bytes at the same time)
    full_set = {(f.arbitration_id, f.timestamp, bytes(f.data)) for f in full.frames}
    assert all((f.arbitration_id, f.timestamp, bytes(f.data)) in full_set for f in lossy.frames)


def test_jitter_moves_timestamps_but_keeps_order_per_id_and_the_payloads():
    base = run(seed=3)
    jit = run(seed=3, jitter_ms=1.0)
    assert len(base.frames) == len(jit.frames)
    ts = [f.timestamp for f in jit.frames]
    assert ts == sorted(ts)
    b_groups, j_groups = by_id(base.frames), by_id(jit.frames)
    for fid, frames in j_groups.items():
        t_j = np.array([f.timestamp for f in frames])
        t_b = np.array([f.timestamp for f in b_groups[fid]])
        assert np.all(np.diff(t_j) > 0)
        d = t_j - t_b
        assert 0.7e-3 < d.std() < 1.3e-3 and np.abs(d).max() <= 3e-3 + 1e-9
        assert [bytes(f.data) for f in frames] == [bytes(f.data) for f in b_groups[fid]]


def test_t0_offsets_every_timestamp():
    a = run(seed=3)
    b = run_scenario(Scenario(duration_s=DUR, seed=3, t0=1000.0))
    assert b.frames[0].timestamp == 1000.0
    assert np.allclose([f.timestamp - 1000.0 for f in b.frames], [f.timestamp for f in a.frames])
    assert [bytes(f.data) for f in a.frames] == [bytes(f.data) for f in b.frames]


def test_random_scenario_draws_faults_in_their_incipient_ranges():
    rng = np.random.default_rng(0)
    for _ in range(20):
        sc = random_scenario(rng, fault="random")
        assert sc.fault is not None and sc.profile is not None
        if sc.fault == "hung_start":
            assert sc.onset_s == 0.0
        else:
            assert 0.25 * sc.duration_s <= sc.onset_s <= 0.7 * sc.duration_s
        assert 250 <= sc.profile.inlet_temp_k <= 320 and 70 <= sc.profile.ambient_pressure_kpa <= 103
    a, b = random_scenario(7, fault="egt_overtemp"), random_scenario(7, fault="egt_overtemp")
    assert a == b and 20 <= a.magnitude <= 80
    assert random_scenario(7).fault is None


@pytest.mark.parametrize("kw, opt", [({"mismatch": 0.5}, "--mismatch"), ({"drop_rate": 1.0}, "--drop-rate"),
                                     ({"jitter_ms": -1}, "--jitter-ms"), ({"noise_scale": -2}, "--noise-scale"),
                                     ({"duration_s": 0.01}, "--duration"), ({"fault": "nope"}, "--fault"),
                                     ({"fault": "sensor_fault", "sensor": "oil_temp"}, "--sensor"),
                                     ({"fault": "sensor_fault", "kind": "wobble"}, "--kind"),
                                     ({"fault": "egt_overtemp", "onset_s": 500.0}, "--onset")])
def test_bad_scenario_values_name_the_option(kw, opt):
    with pytest.raises(UsageError, match=opt):
        Scenario(**kw)


def test_sim_command_writes_mcap_with_truth_and_labels_and_candump_log(tmp_path, capsys):
    from gateway.recording.reader import iter_frames, iter_json
    out = tmp_path / "s.mcap"
    assert main(["sim", "--duration", "5", "--seed", "2", "--fault", "sensor_fault", "--sensor", "egt",
                 "--kind", "bias", "--onset", "2", "--magnitude", "3", "-o", str(out)]) == 0
    ref = run_scenario(Scenario(duration_s=5, seed=2, fault="sensor_fault", sensor="egt", kind="bias",
                                onset_s=2, magnitude=3))
    got = [(m.arbitration_id, bytes(m.data)) for m, _ in iter_frames(out)]
    assert got == [(f.arbitration_id, bytes(f.data)) for f in ref.frames]
    truth = list(iter_json(out, "/sim/truth"))
    assert len(truth) == len(ref.truth) and truth[10]["egt"] == pytest.approx(ref.truth[10]["egt"])
    labels = list(iter_json(out, "/sim/labels"))
    assert len(labels) == 1 and labels[0]["fault"] == "sensor_fault" and labels[0]["magnitude"] == 3
    log = tmp_path / "s.log"
    assert main(["sim", "--duration", "2", "-o", str(log)]) == 0
    with can.LogReader(str(log)) as reader:
        frames = list(reader)
    assert len(frames) == len(run_scenario(Scenario(duration_s=2)).frames)
    assert main(["sim", "--duration", "2", "--drop-rate", "2", "-o", str(log)]) == 2
    assert "--drop-rate" in capsys.readouterr().err
    assert main(["sim", "--duration", "2", "-o", str(tmp_path / "x.txt")]) == 2


def test_sim_command_sends_onto_a_virtual_bus():
    rx = can.Bus(interface="virtual", channel="apugw-sim-test", receive_own_messages=False)
    try:
        assert main(["sim", "--duration", "0.3", "-i", "virtual", "-c", "apugw-sim-test"]) == 0
        got = []
        while (m := rx.recv(timeout=0.2)) is not None:
            got.append(m)
    finally:
        rx.shutdown()
    ref = run_scenario(Scenario(duration_s=0.3))
    assert [bytes(m.data) for m in got] == [bytes(f.data) for f in ref.frames]


def _edge_and_random_values(rng, sig, n):
    """Physical values for one signal: its limits, just inside/outside them, half-quantum ties
    (where rounding decides), values far outside, infinities, integers, and uniform draws."""
    lo, hi, q, off = float(sig.minimum), float(sig.maximum), float(sig.scale), float(sig.offset)
    edges = [lo, hi, lo - q, hi + q, lo + q / 2, hi - q / 2, lo - 1e-9, hi + 1e-9, -1e12, 1e12,
             float("inf"), float("-inf"), 0.0, -0.0, int(lo), int(hi)]
    ties = [off + (k + 0.5) * q for k in rng.integers(0, int((hi - lo) / q), size=n // 4)]
    uni = rng.uniform(lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo), size=n).tolist()
    ints = rng.integers(int(lo) - 2, int(hi) + 3, size=n // 8).tolist()
    return edges + ties + uni + ints


def test_ecu_packing_is_bit_identical_to_cantools_encode_with_the_cantools_e2e_crc():
    """The ECU's prepared packing against cantools' Message.encode + compute_profile2_crc (the
    packing it replaced): same bytes for every message on thousands of values per signal."""
    from sim.ecu import EcuFrameEncoder
    db = load_database()
    enc = EcuFrameEncoder()
    rng = np.random.default_rng(20261213)
    for name in ECU_MESSAGES:
        m = db.get_message_by_name(name)
        did = e2e_data_id(m)
        data_sigs = [s for s in m.signals if s.name not in ("CRC", "Counter")]
        columns = {s.name: _edge_and_random_values(rng, s, 3000) for s in data_sigs}
        rows = max(len(c) for c in columns.values())
        counter = enc.msgs[name].counter
        for r in range(rows):
            vals = {k: c[(r + 31 * i) % len(c)] for i, (k, c) in enumerate(columns.items())}  # edges meet other values
            got = enc.payload(name, vals)
            clipped = {s.name: min(max(vals[s.name], s.minimum), s.maximum) for s in data_sigs}
            want = bytearray(m.encode({"CRC": 0, "Counter": counter, **clipped}, scaling=True, padding=False,
                                      strict=False))
            want[0] = compute_profile2_crc(bytes(want), did)
            assert got == bytes(want), (name, vals)
            counter = (counter + 1) & 0x0F


def test_ecu_profile2_crc_equals_cantools_on_random_payloads_and_every_data_id():
    from sim.ecu import profile2_crc
    rng = np.random.default_rng(7)
    for did in range(256):
        for length in (2, 3, 8, 8, 8, 64):
            payload = rng.integers(0, 256, size=length, dtype=np.uint8).tobytes()
            assert profile2_crc(payload, did) == compute_profile2_crc(payload, did)
    for payload in (bytes(8), b"\xff" * 8, bytes(range(8)), b"\x00\x01"):
        for did in (0, 1, 0x7F, 0x80, 0xFF):
            assert profile2_crc(payload, did) == compute_profile2_crc(payload, did)
    assert profile2_crc(bytearray(b"\x00\x01"), 5) == compute_profile2_crc(b"\x00\x01", 5)


def test_ecu_packing_refuses_a_value_it_cannot_encode():
    from sim.ecu import EcuFrameEncoder
    enc = EcuFrameEncoder()
    with pytest.raises(ValueError):
        enc.payload("APU_EngineData1", {"RotorSpeed": float("nan"), "EGT": 700.0, "FuelFlow": 50.0})
    with pytest.raises(KeyError):
        enc.payload("APU_EngineData1", {"RotorSpeed": 100.0, "EGT": 700.0})
