"""The gateway transmits only on its own ids, only frames the pipeline computed, and nothing in listen-only."""

import can
from cantools.autosar.end_to_end import compute_profile2_crc
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gateway.config import load_config
from gateway.contract import e2e_data_id, load_database
from gateway.pipeline import CollectingSink, Pipeline
from sim.scenario import Scenario, run_scenario

DB = load_database()
CFG = load_config()
OWN = {(m.frame_id, m.is_extended_frame) for m in DB.messages if "APU_GW" in m.senders}
ECU = run_scenario(Scenario(duration_s=8.0, seed=21)).frames

frames_st = st.lists(
    st.builds(lambda fid, ext, data, fd: can.Message(arbitration_id=fid & (0x1FFFFFFF if ext else 0x7FF),
                                                     is_extended_id=ext, data=data[: 64 if fd else 8], is_fd=fd,
                                                     check=False),
              st.one_of(st.sampled_from(sorted(f for f, _ in OWN)), st.integers(0, 0x1FFFFFFF)),
              st.booleans(), st.binary(max_size=64), st.booleans()),
    max_size=30)


def _feed(p, injected, every=40):
    tx = []
    k = 0
    for i, f in enumerate(ECU):
        tx += p.on_frame(f)
        if i % every == 0 and k < len(injected):
            m = injected[k]
            m.timestamp = f.timestamp
            tx += p.on_frame(m)
            k += 1
    return tx


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(injected=frames_st)
def test_only_own_ids_and_valid_frames_are_ever_sent(injected):
    p = Pipeline(DB, CFG, CollectingSink(keep_frames=False))
    tx = _feed(p, injected)
    assert tx, "the gateway sends its periodic frames"
    for m in tx:
        assert (m.arbitration_id, m.is_extended_id) in OWN
        msg = DB.get_message_by_frame_id(m.arbitration_id)
        assert len(m.data) == msg.length and not m.is_fd
        did = e2e_data_id(msg)
        if did is not None:
            assert m.data[0] == compute_profile2_crc(m.data, did)
    # a frame on one of the gateway's own ids from another node is counted, never obeyed
    clashes = sum(1 for m in injected if (m.arbitration_id, m.is_extended_id) in OWN)
    assert p.stats.clashes == clashes


def test_listen_only_sends_nothing_and_logs_no_tx():
    sink = CollectingSink()
    p = Pipeline(DB, CFG, sink, listen_only=True)
    assert _feed(p, []) == []
    assert p.stats.frames_tx == 0 and all(d == "rx" for _m, d in sink.frames)
    assert p.stats.vectors > 300  # it still diagnoses
