"""Bad files: `apugw replay` and `apugw play` name the file and the line (or byte), process what can be
read, exit 2 where nothing could be read, and never leave a half-written output without saying so.

Files: a truncated and a corrupted .mcap (several chunks), a .log with garbage lines, an .asc with a
broken header, an empty file of every suffix, a file of the wrong format under a known suffix.
`play` runs on python-can's virtual bus; a second bus on the same channel counts what arrived.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import can
import pytest

from gateway.cli import main
from gateway.recording import McapLog
from gateway.recording.reader import iter_frames, summary
from test_player_helpers import write_recording
from test_reliability_helpers import frame_key, steady_frames

FRAMES = steady_frames(6.0, seed=11)        # 1,080 frames over 6 s: six 1-s chunks in an MCAP


def _mcap(path: Path, frames=FRAMES) -> Path:
    with McapLog(path) as log:
        for m in frames:
            log.frame(m)
    return path


def _rx(path: Path) -> list[can.Message]:
    return [m for m, d in iter_frames(path) if d == "rx"]


def _replay(capsys, path: Path, *extra: str) -> tuple[int, str, str]:
    rc = main(["replay", str(path), *extra])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _garbage_log(tmp: Path) -> tuple[Path, list[int], int]:
    good = write_recording(tmp / "good.log", FRAMES[:300])
    lines = good.read_text().splitlines()
    bad = {5: "garbage here", 40: "(12.3) vcan0 ZZZ#11", 77: "(1.0) vcan0 140#0102030405060708090A0B0C0D0E0F1011",
           120: "(abc) vcan0 140#00", 200: "\x00\x01\x02 binary junk"}
    for at in sorted(bad):
        lines.insert(at - 1, bad[at])
    p = tmp / "garbage.log"
    p.write_text("\n".join(lines) + "\n")
    return p, sorted(bad), 300


# ----------------------------------------------------------------------------- replay

def test_replay_truncated_mcap_names_the_damage_and_processes_what_is_there(tmp_path, capsys):
    src = _mcap(tmp_path / "run.mcap")
    data = src.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    readable = _rx(cut)
    assert 0 < len(readable) < len(FRAMES)
    rc, out, err = _replay(capsys, cut, "--log", str(tmp_path / "out.mcap"))
    assert rc == 0, err
    assert re.search(r"cut\.mcap at byte \d+: .*(truncated|past the end)", err), err
    assert f"{len(readable):,} frames" in err
    got = _rx(tmp_path / "out.mcap")
    assert [frame_key(m) for m in got] == [frame_key(m) for m in readable]
    assert summary(tmp_path / "out.mcap")["complete"]


def test_replay_corrupted_mcap_skips_the_bad_chunk_and_reads_on(tmp_path, capsys):
    src = _mcap(tmp_path / "run.mcap")
    data = bytearray(src.read_bytes())
    mid = len(data) // 2
    for i in range(mid, mid + 64):
        data[i] ^= 0x5A
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    rc, out, err = _replay(capsys, bad, "--log", str(tmp_path / "out.mcap"))
    assert rc == 0, err
    assert re.search(r"bad\.mcap at byte \d+: corrupted", err), err
    got = _rx(tmp_path / "out.mcap")
    assert 0 < len(got) < len(FRAMES)
    # frames after the damaged chunk were read too (the last second of the file is there)
    assert max(m.timestamp for m in got) >= FRAMES[-1].timestamp - 0.05
    # the counters saw the missing chunk (frames lost), the diagnosis did not call it an engine fault
    assert "counter_lost" in err and "final health NORMAL" in err


def test_replay_mcap_cut_inside_its_first_chunk_is_exit_2_naming_the_file(tmp_path, capsys):
    src = _mcap(tmp_path / "run.mcap", FRAMES[:50])
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src.read_bytes()[:300])
    rc, out, err = _replay(capsys, cut)
    assert rc == 2
    assert "cut.mcap" in err and "no CAN frame could be read" in err and "at byte" in err


def test_replay_log_with_garbage_lines_names_each_line(tmp_path, capsys):
    p, bad_lines, n_good = _garbage_log(tmp_path)
    rc, out, err = _replay(capsys, p, "--log", str(tmp_path / "out.mcap"))
    assert rc == 0, err
    for n in bad_lines:
        assert f"garbage.log:{n}:" in err, (n, err)
    assert f"{n_good:,} frames" in err and f"{len(bad_lines)} unreadable lines" in err
    assert len(_rx(tmp_path / "out.mcap")) == n_good


def test_replay_asc_with_a_broken_header_names_the_line_and_reads_the_frames(tmp_path, capsys):
    good = write_recording(tmp_path / "good.asc", FRAMES[:200])
    lines = good.read_text().splitlines()
    lines[0] = "@@@ this is not an ASC header @@@"
    lines[1] = "base hax  timestamps sideways"
    p = tmp_path / "hdr.asc"
    p.write_text("\n".join(lines) + "\n")
    rc, out, err = _replay(capsys, p)
    assert rc == 0, err
    assert "hdr.asc:1:" in err and "hdr.asc:2:" in err
    assert "200 frames" in err


@pytest.mark.parametrize("suffix", [".mcap", ".log", ".asc", ".blf", ".trc", ".csv"])
def test_replay_empty_file_is_exit_2_naming_it(tmp_path, capsys, suffix):
    p = tmp_path / f"empty{suffix}"
    p.write_bytes(b"")
    rc, out, err = _replay(capsys, p)
    assert rc == 2
    assert f"empty{suffix}" in err and "empty" in err


@pytest.mark.parametrize("suffix,content", [
    (".blf", "text"), (".mcap", "text"), (".asc", "binary"), (".log", "binary"), (".csv", "asc"),
    (".trc", "text"), (".log", "csv"), (".mcap", "blf")])
def test_replay_wrong_format_under_a_known_suffix_is_exit_2_naming_it(tmp_path, capsys, suffix, content):
    if content == "text":
        data = write_recording(tmp_path / "src.log", FRAMES[:300]).read_bytes()
    elif content == "asc":
        data = write_recording(tmp_path / "src.asc", FRAMES[:300]).read_bytes()
    elif content == "csv":
        data = b"".join(b"%d,hello,world,%d\n" % (k, k * 7) for k in range(400))
    elif content == "blf":
        data = write_recording(tmp_path / "src.blf", FRAMES[:300]).read_bytes()
    else:
        data = os.urandom(20000)
    p = tmp_path / f"wrong{suffix}"
    p.write_bytes(data)
    rc, out, err = _replay(capsys, p, "--log", str(tmp_path / "out.mcap"))
    assert rc == 2, err
    assert f"wrong{suffix}" in err and "no CAN frame could be read" in err
    # the output log was started: it is closed properly and the user is told what it holds
    assert "out.mcap" in err and "only what was processed" in err
    assert summary(tmp_path / "out.mcap")["complete"]


def test_replay_missing_file_and_unknown_suffix_are_exit_2(tmp_path, capsys):
    rc, out, err = _replay(capsys, tmp_path / "nope.log")
    assert rc == 2 and "nope.log" in err
    p = tmp_path / "x.pcap"
    p.write_bytes(b"1234")
    rc, out, err = _replay(capsys, p)
    assert rc == 2 and "x.pcap" in err and "unknown log format" in err


# ----------------------------------------------------------------------------- play

def _play(capsys, path: Path, channel: str) -> tuple[int, str, str, list[can.Message]]:
    rx = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        rc = main(["play", str(path), "-i", "virtual", "-c", channel, "--speed", "200"])
        got = []
        while (m := rx.recv(timeout=0.05)) is not None:
            got.append(m)
    finally:
        rx.shutdown()
    cap = capsys.readouterr()
    return rc, cap.out, cap.err, got


def test_play_log_with_garbage_lines_names_them_and_plays_the_rest(tmp_path, capsys, virtual_channel):
    p, bad_lines, n_good = _garbage_log(tmp_path)
    rc, out, err, got = _play(capsys, p, virtual_channel)
    assert rc == 0, err
    for n in bad_lines:
        assert f"garbage.log:{n}:" in err
    assert len(got) == n_good
    assert [bytes(m.data) for m in got] == [bytes(m.data) for m in FRAMES[:300]]


def test_play_truncated_mcap_plays_what_is_readable(tmp_path, capsys, virtual_channel):
    src = _mcap(tmp_path / "run.mcap")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src.read_bytes()[: int(src.stat().st_size * 0.6)])
    readable = _rx(cut)
    rc, out, err, got = _play(capsys, cut, virtual_channel)
    assert rc == 0, err
    assert "cut.mcap" in err and ("truncated" in err or "past the end" in err)
    assert len(got) == len(readable)


@pytest.mark.parametrize("name,data", [("empty.log", b""), ("wrong.blf", b"(1.0) vcan0 140#00\n" * 50),
                                       ("wrong.mcap", b"not an mcap at all\n" * 50)])
def test_play_unreadable_file_is_exit_2_and_sends_nothing(tmp_path, capsys, virtual_channel, name, data):
    p = tmp_path / name
    p.write_bytes(data)
    rc, out, err, got = _play(capsys, p, virtual_channel)
    assert rc == 2
    assert name in err
    assert got == []


def test_play_names_the_byte_offset_of_mcap_damage(tmp_path, capsys, virtual_channel):
    src = _mcap(tmp_path / "run.mcap")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src.read_bytes()[: int(src.stat().st_size * 0.6)])
    rc, out, err, got = _play(capsys, cut, virtual_channel)
    assert re.search(r"cut\.mcap at byte \d+", err), err
