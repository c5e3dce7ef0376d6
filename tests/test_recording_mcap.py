"""McapLog -> MCAP file -> mcap's own reader and ours: frames, JSON topics, schemas, attachment,
metadata, damage, write errors."""

from __future__ import annotations

import errno
import json
import math
import os
from pathlib import Path

import can
import jsonschema
import pytest
from mcap.reader import make_reader

from gateway.contract import HYPOTHESES, MEASURED_NAMES, default_dbc_path
from gateway.errors import UsageError
from gateway.recording import McapLog, schemas
from gateway.recording.reader import iter_frames, iter_json, summary


def sample_frames(t0: float = 1000.0) -> list[tuple[can.Message, str]]:
    f = [
        (can.Message(timestamp=t0, arbitration_id=0x140, is_extended_id=False, data=bytes(range(8)),
                     channel="vcan0"), "rx"),
        (can.Message(timestamp=t0 + 0.001, arbitration_id=0x18FECA80, is_extended_id=True,
                     data=b"\xff\x00\x12\x34", channel="vcan0"), "tx"),
        (can.Message(timestamp=t0 + 0.002, arbitration_id=0x123, is_extended_id=False, is_fd=True,
                     bitrate_switch=True, error_state_indicator=True, data=bytes(range(64)), channel=1), "rx"),
        (can.Message(timestamp=t0 + 0.003, arbitration_id=0x124, is_extended_id=False, is_remote_frame=True,
                     dlc=4), "rx"),
        (can.Message(timestamp=t0 + 0.004, is_error_frame=True, arbitration_id=0x20000004 & 0x1FFFFFFF,
                     data=bytes(8), channel='we"ird\\chan'), "rx"),
        (can.Message(timestamp=t0 + 0.005, arbitration_id=0x7FF, is_extended_id=False, data=b""), "tx"),
    ]
    for i in range(300):
        f.append((can.Message(timestamp=t0 + 0.01 + i * 0.01, arbitration_id=0x140 + i % 4,
                              is_extended_id=False, data=bytes([i % 256] * 8)), "rx"))
    return f


def same(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id == b.arbitration_id and a.is_extended_id == b.is_extended_id and a.is_fd == b.is_fd
            and a.bitrate_switch == b.bitrate_switch and a.error_state_indicator == b.error_state_indicator
            and a.is_remote_frame == b.is_remote_frame and a.is_error_frame == b.is_error_frame
            and a.dlc == b.dlc and bytes(a.data) == bytes(b.data) and abs(a.timestamp - b.timestamp) < 1e-6
            and (None if a.channel is None else str(a.channel)) == b.channel)


def write_full_log(path: Path) -> dict:
    frames = sample_frames()
    state_names = ["rotor_speed", "egt", "oil_pressure", "fuel_flow", "vibration", "egt_bias"]
    objs: dict[str, list[dict]] = {}
    with McapLog(path, dbc_path=default_dbc_path(), metadata={"command": "apugw run -i virtual"},
                 config={"gateway": {"beta": 0.95}, "ekf": {"q": [1.0, 2.0]}}) as log:
        for topic, schema in schemas.standard(state_names, sim=True).items():
            log.add_channel(topic, schema)
        for k, (msg, d) in enumerate(frames):
            log.frame(msg, d, "bus")
            if k % 50 != 0:
                continue
            t = msg.timestamp
            pub = {
                "/apu/measurement": {"t": t, **{n: 1.0 for n in MEASURED_NAMES}, "mode": 3, "speed_setpoint": 50500,
                                     "fuel_command": 50.0, "generator_load": 40, "bleed_demand": 0,
                                     "starter_on": 0, "inlet_temp": 288.15, "ambient_pressure": 101.3,
                                     "oil_temp": float("nan")},
                "/apu/estimate": {"t": t, "state": {n: 1.5 for n in state_names},
                                  "std": {n: 0.1 for n in state_names}},
                "/apu/innovation": {"t": t, "innovation": {n: (float("nan") if n == "egt" else 0.5)
                                                           for n in MEASURED_NAMES},
                                    "normalized": {n: 0.2 for n in MEASURED_NAMES}, "nis": 1.2, "dof": 4,
                                    "gated": ["egt"]},
                "/apu/posterior": {"t": t, "posterior": {h: 1 / len(HYPOTHESES) for h in HYPOTHESES},
                                   "map": "healthy", "map_probability": 1 / len(HYPOTHESES)},
                "/apu/health": {"t": t, "health_state": "NORMAL", "decision": "healthy", "alarms": [],
                                "event": None if k else {"kind": "raised", "fault": "egt_overtemp", "spn": 520192,
                                                         "fmi": 0, "occurrence_count": 1}},
                "/gateway/stats": {"t": t, "frames_rx": k, "frames_tx": 0, "rates_fps": {"APU_EngineData1": 100.0},
                                   "errors": {"crc": 0}, "unknown_ids": 0, "clashes": 0, "dropped": 0,
                                   "log_errors": 0},
                "/sim/truth": {"t": t, **{n: 2.0 for n in MEASURED_NAMES}, "fault_level": 0.0},
            }
            if k == 0:
                pub["/sim/labels"] = {"t": t, "fault": "healthy", "onset_s": None, "ramp_s": None,
                                      "magnitude": 0.0, "sensor": None, "kind": None, "seed": 7, "mismatch": 0.02,
                                      "noise_scale": 1.0, "duration_s": 3.0}
            for topic, obj in pub.items():
                log.json(topic, t, obj)
                objs.setdefault(topic, []).append(obj)
        assert log.log_errors == 0 and log.error is None
    return {"frames": frames, "objs": objs}


@pytest.fixture(scope="module")
def full_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    written = write_full_log(path)
    return path, written


def test_frames_round_trip_through_the_mcap_library(full_log):
    path, written = full_log
    with open(path, "rb") as f:
        reader = make_reader(f)
        got = [(json.loads(m.data), m.log_time) for _, ch, m in reader.iter_messages(topics=["/can/frames"])]
        header = reader.get_header()
        stats = reader.get_summary().statistics
    assert header.profile == "apugw" and header.library.startswith("apu-gateway ")
    assert len(got) == len(written["frames"])
    assert stats.message_count == len(written["frames"]) + sum(len(v) for v in written["objs"].values())
    for (obj, log_time), (msg, d) in zip(got, written["frames"]):
        assert bytes.fromhex(obj["data"]) == bytes(msg.data)
        assert obj["dir"] == d and obj["ts_src"] == "bus"
        assert log_time == int(msg.timestamp * 1e9)
    fd = got[2][0]
    assert fd["fd"] and fd["brs"] and fd["esi"] and fd["dlc"] == 64 and len(fd["data"]) == 128
    assert got[3][0]["rtr"] and got[3][0]["dlc"] == 4 and got[3][0]["data"] == ""
    assert got[4][0]["err"] and got[4][0]["channel"] == 'we"ird\\chan'


def test_our_reader_gives_back_the_same_messages(full_log):
    path, written = full_log
    problems = []
    back = list(iter_frames(path, problems))
    assert problems == []
    assert len(back) == len(written["frames"])
    for (m, d), (orig, od) in zip(back, written["frames"]):
        assert same(orig, m), (orig, m)
        assert d == od and m.is_rx == (od == "rx")


def test_every_json_message_validates_against_its_channel_schema(full_log):
    path, written = full_log
    with open(path, "rb") as f:
        reader = make_reader(f)
        summ = reader.get_summary()
        checked = {}
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            sch = json.loads(schema.data)
            jsonschema.Draft202012Validator.check_schema(sch)
            obj = json.loads(message.data)  # strict JSON: no NaN tokens
            jsonschema.validate(obj, sch, cls=jsonschema.Draft202012Validator)
            assert message.log_time == int(obj["t"] * 1e9)
            checked[channel.topic] = checked.get(channel.topic, 0) + 1
    assert set(checked) == {"/can/frames", *written["objs"]}
    for topic, objs in written["objs"].items():
        assert checked[topic] == len(objs)
    assert len(summ.channels) == len(checked)


def test_nan_is_written_as_null(full_log):
    path, _ = full_log
    m = next(iter_json(path, "/apu/measurement"))
    assert m["oil_temp"] is None and m["rotor_speed"] == 1.0
    inn = next(iter_json(path, "/apu/innovation"))
    assert inn["innovation"]["egt"] is None


def test_measurement_schema_comes_from_the_dbc():
    s = schemas.measurement()["properties"]
    assert s["rotor_speed"]["minimum"] == 0 and s["rotor_speed"]["maximum"] == 65000
    assert "rpm" in s["rotor_speed"]["description"]
    assert s["oil_temp"]["minimum"] == -100 and "degC" in s["oil_temp"]["description"]
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"t": 0, **{k: 70000 for k in s if k != "t"}}, schemas.measurement())


def test_dbc_attachment_and_metadata(full_log):
    path, _ = full_log
    with open(path, "rb") as f:
        reader = make_reader(f)
        atts = list(reader.iter_attachments())
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert [(a.name, a.media_type) for a in atts] == [("apu.dbc", "application/x-dbc")]
    assert atts[0].data == default_dbc_path().read_bytes()
    assert meta["apugw"]["command"] == "apugw run -i virtual"
    for k in ("python", "python-can", "cantools", "numpy", "mcap", "apu-gateway", "command_line"):
        assert meta["apugw"][k]
    assert json.loads(meta["config"]["gateway"]) == {"beta": 0.95}
    assert json.loads(meta["config"]["ekf"]) == {"q": [1.0, 2.0]}
    s = summary(path)
    assert s["complete"] and s["problems"] == [] and s["channels"]["/can/frames"]["count"] == 306
    assert s["attachments"][0]["name"] == "apu.dbc" and s["metadata"]["config"]


def test_chunks_are_small_and_time_bounded(full_log):
    path, _ = full_log
    with open(path, "rb") as f:
        idx = make_reader(f).get_summary().chunk_indexes
    assert len(idx) >= 3
    for c in idx:
        assert c.message_end_time - c.message_start_time <= 1_000_000_000
        assert c.uncompressed_size <= 64 * 1024 + 2048


@pytest.mark.parametrize("fraction", [0.02, 0.3, 0.55, 0.8, 0.97, 0.9999])
def test_truncated_file_reads_up_to_the_damage(full_log, tmp_path, fraction):
    path, written = full_log
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    problems = []
    back = list(iter_frames(cut, problems))
    assert problems, "a truncated file must be reported"
    assert problems[0].offset is not None and problems[0].offset <= len(data)
    # a prefix of what was written, nothing invented
    for (m, _), (orig, _) in zip(back, written["frames"]):
        assert same(orig, m)
    s = summary(cut)
    assert not s["complete"] and s["problems"]
    if fraction > 0.97:
        assert len(back) == len(written["frames"])  # only the summary section is gone


def test_corrupted_chunk_is_skipped_and_reading_resumes(full_log, tmp_path):
    path, written = full_log
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        idx = make_reader(f).get_summary().chunk_indexes
    victim = idx[1]
    # flip bytes inside the compressed data of the second chunk (record framing stays intact)
    mid = victim.chunk_start_offset + victim.chunk_length - 20
    for i in range(mid, mid + 8):
        data[i] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    problems = []
    back = list(iter_frames(bad, problems))
    assert any(p.offset == victim.chunk_start_offset for p in problems), [str(p) for p in problems]
    assert 0 < len(back) < len(written["frames"])
    assert back[-1][0].timestamp == written["frames"][-1][0].timestamp  # chunks after it were read


def test_garbage_file_and_missing_magic_are_reported(tmp_path):
    g = tmp_path / "g.mcap"
    g.write_bytes(os.urandom(3000))
    problems = []
    assert list(iter_frames(g, problems)) == []
    assert "not an MCAP file" in problems[0].reason


def test_unwritable_path_is_a_usage_error(tmp_path):
    d = tmp_path / "ro"
    d.mkdir()
    target = d / "x.mcap"
    (d / "x.mcap").mkdir()  # a directory where the file should go: cannot be opened even as root
    with pytest.raises(UsageError, match=str(target)):
        McapLog(target)
    with pytest.raises(UsageError, match="/proc/"):
        McapLog("/proc/apugw-no-such-dir/x.mcap")


def test_close_is_idempotent_and_deferred_inside_a_write(tmp_path):
    log = McapLog(tmp_path / "a.mcap")
    log.frame(can.Message(timestamp=1.0, arbitration_id=1, data=b"\x01"))
    log._busy = True          # as if a signal handler ran while frame() was inside the writer
    log.close()
    assert not log.closed and log._close_requested
    log._busy = False
    log.frame(can.Message(timestamp=1.1, arbitration_id=2, data=b"\x02"))  # finishes, then closes
    assert log.closed
    log.close()
    log.frame(can.Message(timestamp=1.2, arbitration_id=3, data=b"\x03"))   # ignored, no exception
    s = summary(tmp_path / "a.mcap")
    assert s["complete"] and s["channels"]["/can/frames"]["count"] == 2


def test_non_finite_timestamp_uses_host_time(tmp_path):
    with McapLog(tmp_path / "n.mcap") as log:
        log.frame(can.Message(timestamp=float("nan"), arbitration_id=1, data=b""))
    (m, _), = list(iter_frames(tmp_path / "n.mcap"))
    assert math.isfinite(m.timestamp) and m.timestamp > 1e9
    obj = next(iter_json(tmp_path / "n.mcap", "/can/frames"))
    assert obj["ts_src"] == "host"


def _fill_until_error(log: McapLog, n: int = 20000) -> int:
    for i in range(n):
        log.frame(can.Message(timestamp=1000 + i * 0.001, arbitration_id=0x140 + i % 7,
                              data=os.urandom(8)), "rx")  # random data: zstd cannot shrink it
        log.json("/gateway/stats", 1000 + i * 0.001, {"t": 1000 + i * 0.001, "frames_rx": i, "frames_tx": 0,
                                                      "rates_fps": {}, "errors": {}, "unknown_ids": 0,
                                                      "clashes": 0, "dropped": 0, "log_errors": log.log_errors})
    return n


def test_full_disk_mid_run_does_not_raise_and_is_counted(tiny_disk):
    path = tiny_disk / "full.mcap"
    log = McapLog(path)
    log.add_channel("/gateway/stats", schemas.stats())
    _fill_until_error(log)
    assert log.failed and log.log_errors > 1000
    assert str(path) in log.error and "No space left" in log.error
    log.close()
    log.close()
    problems = []
    got = list(iter_frames(path, problems))
    assert len(got) > 100 and problems  # what made it to disk is readable; the damage is reported


class _FailingStream:
    """A binary stream that raises OSError(EIO) after `budget` bytes."""

    def __init__(self, inner, budget: int) -> None:
        self.inner, self.budget = inner, budget

    def write(self, b) -> int:
        self.budget -= len(b)
        if self.budget < 0:
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        return self.inner.write(b)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_io_error_mid_run_simulated(tmp_path):
    log = McapLog(tmp_path / "eio.mcap")
    log.add_channel("/gateway/stats", schemas.stats())
    log._writer._Writer__stream = _FailingStream(log._file, 50_000)  # the Writer's output stream
    _fill_until_error(log, 5000)
    assert log.failed and log.log_errors > 100 and "Input/output error" in log.error
    log.close()


def test_statistics_match_what_was_written(full_log):
    path, written = full_log
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    by_topic = {s.channels[cid].topic: n for cid, n in s.statistics.channel_message_counts.items()}
    assert by_topic["/can/frames"] == len(written["frames"])
    for topic, objs in written["objs"].items():
        assert by_topic[topic] == len(objs)
    assert s.statistics.message_start_time == int(written["frames"][0][0].timestamp * 1e9)


def test_schema_violations_helper(full_log, tmp_path):
    from gateway.recording.reader import schema_violations
    path, _ = full_log
    assert schema_violations(path) == {}
    with McapLog(tmp_path / "v.mcap") as log:
        log.add_channel("/apu/posterior", schemas.posterior())
        log.json("/apu/posterior", 1.0, {"t": 1.0, "posterior": {"healthy": 2.0}, "map": "x", "map_probability": 1})
    v = schema_violations(tmp_path / "v.mcap")
    assert list(v) == ["/apu/posterior"] and len(v["/apu/posterior"]) == 1



def test_message_indexes_and_statistics_of_the_log_match_the_chunks(tmp_path):
    """Each chunk's MessageIndex records (as the mcap Writer makes them) point at that chunk's messages,
    in order per channel, with their log times; the chunk indexes' time ranges and the statistics agree."""
    from mcap.records import Chunk, ChunkIndex, MessageIndex, Statistics
    from mcap.stream_reader import StreamReader, breakup_chunk

    path = tmp_path / "idx.mcap"
    sent: dict[str, list[int]] = {}
    with McapLog(path, chunk_size=4096) as log:
        log.add_channel("/apu/health", schemas.health())
        log.add_channel("/gateway/stats", schemas.stats())
        for i, (msg, direction) in enumerate(sample_frames()):
            log.frame(msg, direction)
            sent.setdefault("/can/frames", []).append(int(msg.timestamp * 1e9))
            if i % 7 == 0:
                log.json("/apu/health", msg.timestamp, {"t": msg.timestamp, "health_state": "NORMAL",
                                                        "decision": "healthy", "alarms": [], "event": None})
                sent.setdefault("/apu/health", []).append(int(msg.timestamp * 1e9))
            if i % 50 == 3:  # out of time order within the chunk, and a text record
                t = msg.timestamp - 0.5
                log.json_text("/gateway/stats", t, b'{"t":%r,"frames_rx":%d}' % (t, i))
                sent.setdefault("/gateway/stats", []).append(int(t * 1e9))
    with open(path, "rb") as f:
        records = list(StreamReader(f, skip_magic=False, emit_chunks=True).records)
    chunks = [r for r in records if isinstance(r, Chunk)]
    assert len(chunks) >= 5
    indexes: list[list] = []
    for r in records:
        if isinstance(r, Chunk):
            indexes.append([])
        elif isinstance(r, MessageIndex):
            indexes[-1].append(r)
    by_channel: dict[int, list[int]] = {}
    for chunk, idx in zip(chunks, indexes):
        data = chunk.data if chunk.compression == "" else __import__("zstandard").decompress(chunk.data)
        messages = {}
        offset = 0
        for rec in breakup_chunk(chunk, validate_crc=True):
            if type(rec).__name__ == "Message":
                messages[offset] = rec
            offset += 9 + int.from_bytes(data[offset + 1:offset + 9], "little")
        assert sum(len(i.records) for i in idx) == len(messages)
        for mi in idx:
            for log_time, off in mi.records:
                m = messages[off]
                assert m.channel_id == mi.channel_id and m.log_time == log_time
                by_channel.setdefault(mi.channel_id, []).append(log_time)
        times = [m.log_time for m in messages.values()]
        assert chunk.message_start_time == min(times) and chunk.message_end_time == max(times)
    with open(path, "rb") as f:
        summary_ = make_reader(f).get_summary()
    topic = {cid: c.topic for cid, c in summary_.channels.items()}
    assert {topic[cid]: times for cid, times in by_channel.items()} == sent
    stats: Statistics = summary_.statistics
    assert stats.message_count == sum(len(v) for v in sent.values())
    assert {topic[cid]: n for cid, n in stats.channel_message_counts.items()} == {k: len(v) for k, v in sent.items()}
    every = [t for v in sent.values() for t in v]
    assert stats.message_start_time == min(every) and stats.message_end_time == max(every)
    assert all(isinstance(ci, ChunkIndex) for ci in summary_.chunk_indexes)
