"""`apugw play` end to end on python-can's virtual bus: what arrives, in which order, and errors."""

from __future__ import annotations

from pathlib import Path

import can
import pytest

from gateway.cli import main
from gateway.recording import McapLog
from sim.player import FrameSelection, Pacer, PlaybackSchedule, play
from test_player_helpers import ecu_frames, write_recording


def _drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (m := bus.recv(timeout=0)) is not None:
        out.append(m)
    return out


def _key(m: can.Message):
    return (m.arbitration_id, bytes(m.data))


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".csv", ".trc"])
def test_frames_arrive_in_order_with_their_data(tmp_dir, virtual_channel, capsys, suffix):
    frames = ecu_frames(0.2)
    path = write_recording(tmp_dir / f"rec{suffix}", frames)
    with can.Bus(interface="virtual", channel=virtual_channel) as rx:
        rc = main(["play", str(path), "-i", "virtual", "-c", virtual_channel, "--speed", "20"])
        got = _drain(rx)
    out = capsys.readouterr().out
    assert rc == 0
    assert [_key(m) for m in got] == [_key(m) for m in frames]
    assert f"played {len(frames)} of {len(frames)} frames" in out
    assert "p50" in out and "p99" in out and "max" in out


def test_loop_plays_the_file_n_times(tmp_dir, virtual_channel, capsys):
    frames = ecu_frames(0.05)
    path = write_recording(tmp_dir / "rec.log", frames)
    with can.Bus(interface="virtual", channel=virtual_channel) as rx:
        assert main(["play", str(path), "-i", "virtual", "-c", virtual_channel, "--speed", "20", "--loop", "3"]) == 0
        got = _drain(rx)
    assert [_key(m) for m in got] == [_key(m) for m in frames] * 3
    assert "3 passes" in capsys.readouterr().out


class RecordingPacer(Pacer):
    """The real pacer on a fake clock that jumps to each due time: records what was asked for."""

    def __init__(self):
        self.t = 0.0
        self.asked: list[float] = []
        super().__init__(clock=lambda: self.t, sleep=lambda s: None)

    def wait_until(self, offset):
        self.asked.append(offset)
        self.t = self.start + offset
        return super().wait_until(offset)


def _play_with_fake_clock(path, channel, **schedule_kw):
    pacers = []

    def factory():
        pacers.append(RecordingPacer())
        return pacers[-1]

    with can.Bus(interface="virtual", channel=channel) as rx:
        res = play(path, lambda dst: can.Bus(interface="virtual", channel=channel), FrameSelection(rx_only=False),
                   PlaybackSchedule(**schedule_kw), pacer_factory=factory)
        got = _drain(rx)
    return res, pacers[0].asked, got


def test_speed_scales_the_schedule_the_bus_sees(tmp_dir, virtual_channel):
    frames = ecu_frames(0.1)
    path = write_recording(tmp_dir / "rec.log", frames)
    res, asked, got = _play_with_fake_clock(path, virtual_channel, speed=4.0)
    t0 = frames[0].timestamp
    assert asked == pytest.approx([(m.timestamp - t0) / 4.0 for m in frames], abs=1e-9)
    assert len(got) == res.sent == len(frames)
    assert res.lateness.n == len(frames)


def test_skip_cuts_the_long_gap(tmp_dir, virtual_channel):
    a = ecu_frames(0.05, t0=10.0)
    b = ecu_frames(0.05, t0=40.0)   # a 30 s hole in the recording
    path = write_recording(tmp_dir / "gap.log", a + b)
    res, asked, _ = _play_with_fake_clock(path, virtual_channel, skip=0.5)
    hole = asked[len(a)] - asked[len(a) - 1]
    assert hole == pytest.approx(0.5)
    assert asked[-1] == pytest.approx(0.5 + (a[-1].timestamp - 10.0) + (b[-1].timestamp - 40.0))
    assert res.cut_s == pytest.approx(40.0 - a[-1].timestamp - 0.5)


def test_id_filters(tmp_dir, virtual_channel):
    frames = ecu_frames(0.1)
    path = write_recording(tmp_dir / "rec.log", frames)
    with can.Bus(interface="virtual", channel=virtual_channel) as rx:
        assert main(["play", str(path), "-i", "virtual", "-c", virtual_channel, "--speed", "20", "--id", "0x141"]) == 0
        only = _drain(rx)
        assert main(["play", str(path), "-i", "virtual", "-c", virtual_channel, "--speed", "20",
                     "--exclude-id", "141,7FF"]) == 0
        without = _drain(rx)
    assert only and {m.arbitration_id for m in only} == {0x141}
    assert [_key(m) for m in only] == [_key(m) for m in frames if m.arbitration_id == 0x141]
    assert [_key(m) for m in without] == [_key(m) for m in frames if m.arbitration_id != 0x141]


def test_channel_map_routes_each_recorded_channel_to_its_bus(tmp_dir, virtual_channel, capsys):
    a = ecu_frames(0.05, channel="can0")
    b = [can.Message(timestamp=m.timestamp + 0.0005, arbitration_id=0x7A0, data=bytes([i % 256]) * 2,
                     channel="can1") for i, m in enumerate(a)]
    c = [can.Message(timestamp=m.timestamp + 0.0007, arbitration_id=0x7B0, data=b"\x00", channel="can2") for m in a]
    path = write_recording(tmp_dir / "multi.log", sorted(a + b + c, key=lambda m: m.timestamp))
    dst0, dst1 = virtual_channel + "_0", virtual_channel + "_1"
    with can.Bus(interface="virtual", channel=dst0) as rx0, can.Bus(interface="virtual", channel=dst1) as rx1:
        rc = main(["play", str(path), "-i", "virtual", "--speed", "20", "--map", f"can0={dst0}", "--map",
                   f"can1={dst1}", "--map", "can9=nowhere"])
        got0, got1 = _drain(rx0), _drain(rx1)
    captured = capsys.readouterr()
    assert rc == 0
    assert [_key(m) for m in got0] == [_key(m) for m in a]
    assert [_key(m) for m in got1] == [_key(m) for m in b]
    assert f"{len(c)} by channel" in captured.out
    assert "can9" in captured.err and "can2" in captured.err  # the unmatched map and what the file has


def test_mcap_plays_rx_frames_unless_all(tmp_dir, virtual_channel, capsys):
    frames = ecu_frames(0.05)
    gw = can.Message(arbitration_id=0x300, data=b"\x11" * 8)
    path = tmp_dir / "run.mcap"
    with McapLog(path, metadata={"command": "test"}) as log:
        for i, m in enumerate(frames):
            log.frame(m, "rx")
            if i % 3 == 0:
                gw.timestamp = m.timestamp + 0.0002
                log.frame(gw, "tx")
    n_tx = len(range(0, len(frames), 3))
    with can.Bus(interface="virtual", channel=virtual_channel) as rx:
        assert main(["play", str(path), "-i", "virtual", "-c", virtual_channel, "--speed", "20"]) == 0
        rx_only = _drain(rx)
        assert main(["play", str(path), "-i", "virtual", "-c", virtual_channel, "--speed", "20", "--all"]) == 0
        everything = _drain(rx)
    assert [_key(m) for m in rx_only] == [_key(m) for m in frames]
    assert len(everything) == len(frames) + n_tx
    assert f"{n_tx} tx" in capsys.readouterr().out


def test_bad_lines_are_named_with_their_line_number_and_the_rest_plays(tmp_dir, virtual_channel, capsys):
    frames = ecu_frames(0.05)
    path = write_recording(tmp_dir / "rec.log", frames)
    lines = path.read_text().splitlines()
    lines.insert(2, "this is not a candump line")
    lines.insert(5, "(1000.5) vcan0 14G#ZZ")
    path.write_text("\n".join(lines) + "\n")
    with can.Bus(interface="virtual", channel=virtual_channel) as rx:
        rc = main(["play", str(path), "-i", "virtual", "-c", virtual_channel, "--speed", "20"])
        got = _drain(rx)
    captured = capsys.readouterr()
    assert rc == 0
    assert [_key(m) for m in got] == [_key(m) for m in frames]
    assert f"{path}:3" in captured.err and f"{path}:6" in captured.err
    assert "2 unreadable lines" in captured.out


@pytest.mark.parametrize("content,name", [(None, "missing.log"), ("garbage\nmore garbage\n", "junk.log"),
                                          ("", "empty.log"), ("x", "rec.xyz"), ("not a blf", "fake.blf")])
def test_unreadable_file_exits_2_naming_it(tmp_dir, virtual_channel, capsys, content, name):
    path = tmp_dir / name
    if content is not None:
        path.write_text(content)
    with can.Bus(interface="virtual", channel=virtual_channel) as rx:
        rc = main(["play", str(path), "-i", "virtual", "-c", virtual_channel])
        assert _drain(rx) == []
    err = capsys.readouterr().err
    assert rc == 2
    assert str(path) in err


@pytest.mark.parametrize("args", [["--speed", "0"], ["--loop", "-1"], ["--id", "xyz"], ["--map", "can0"]])
def test_bad_options_exit_2(tmp_dir, virtual_channel, capsys, args):
    path = write_recording(tmp_dir / "rec.log", ecu_frames(0.02))
    assert main(["play", str(path), "-i", "virtual", "-c", virtual_channel, *args]) == 2
    assert "error" in capsys.readouterr().err
