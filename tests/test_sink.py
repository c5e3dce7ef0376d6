"""gateway.sink.Sink: the pipeline's output contract, declared as python-can declares can.Listener."""

from __future__ import annotations

import can
import pytest

from gateway.config import load_config
from gateway.contract import load_database
from gateway.pipeline import Pipeline
from gateway.recording import McapLog
from gateway.recording.reader import iter_frames
from gateway.runtime.sinks import NullSink, TeeSink, TimelineSink
from gateway.sink import CollectingSink, Sink


def test_a_sink_must_keep_frames_and_records_and_gets_the_rest():
    class OnlyFrames(Sink):
        def frame(self, msg, direction="rx", ts_source="bus"):
            pass

    with pytest.raises(TypeError, match="json"):
        OnlyFrames()

    class Counting(Sink):
        def __init__(self):
            self.directions, self.records = [], []

        def frame(self, msg, direction="rx", ts_source="bus"):
            self.directions.append(direction)

        def json(self, topic, t, obj):
            self.records.append(topic)

    sink = Counting()
    assert sink.wants("/apu/posterior") and sink.add_channel("/x", {}) is None
    p = Pipeline(load_database(), load_config(), sink, ts_source="recorded")
    p.on_frame(can.Message(timestamp=1.0, arbitration_id=0x6A0, data=bytes(8), is_extended_id=False))
    p.finish()
    assert sink.directions.count("rx") == 1 and "/gateway/stats" in sink.records


def test_the_gateway_sinks_are_sinks(tmp_path):
    log = McapLog(tmp_path / "a.mcap")
    try:
        for s in (log, CollectingSink(), NullSink(), TimelineSink(), TeeSink(log, NullSink())):
            assert isinstance(s, Sink), type(s).__name__
    finally:
        log.close()


def test_python_can_writes_through_the_logs_public_file(tmp_path):
    """The .mcap python-can writer plugin reads the log's size through McapLog.file."""
    path = tmp_path / "p.mcap"
    w = can.Logger(str(path))
    assert w.file is w.log.file and w.file_size() > 0
    w.on_message_received(can.Message(timestamp=2.0, arbitration_id=0x140, data=bytes(8), is_extended_id=False))
    w.stop()
    assert [m.arbitration_id for m, _d in iter_frames(path)] == [0x140]
