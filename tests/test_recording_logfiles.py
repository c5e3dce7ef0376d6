"""read_frames on every format python-can writes, plus garbage, empty and wrong-format files."""

from __future__ import annotations

import shutil

import can
import pytest

from gateway.errors import UsageError
from gateway.recording.logfiles import KNOWN_SUFFIXES, parse_candump_line, read_frames


def frames() -> list[can.Message]:
    out = [can.Message(timestamp=100 + i * 0.01, arbitration_id=0x140 + i % 4, is_extended_id=False,
                       data=bytes((i + k) % 256 for k in range(i % 9)), channel=0) for i in range(40)]
    out.append(can.Message(timestamp=101, arbitration_id=0x18FECA80, is_extended_id=True, data=bytes(8), channel=0))
    return out


def write(path, msgs) -> None:
    w = can.Logger(str(path))
    for m in msgs:
        w.on_message_received(m)
    w.stop()


@pytest.mark.parametrize("suffix", KNOWN_SUFFIXES)
def test_each_format_written_by_python_can_reads_back(tmp_path, suffix):
    sent = frames()
    path = tmp_path / f"x{suffix}"
    write(path, sent)
    problems = []
    got = list(read_frames(path, problems))
    assert problems == []
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == \
        [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in sent]
    gaps = [round(b.timestamp - a.timestamp, 4) for a, b in zip(got, got[1:])]
    assert gaps == [round(b.timestamp - a.timestamp, 4) for a, b in zip(sent, sent[1:])]


def test_fd_remote_and_error_frames_in_candump_format():
    m = parse_candump_line("(1.5) can0 123##3" + "ab" * 64)
    assert m.is_fd and m.bitrate_switch and m.error_state_indicator and len(m.data) == 64
    r = parse_candump_line("(1.5) can0 7FF#R4")
    assert r.is_remote_frame and r.dlc == 4 and not r.is_extended_id
    e = parse_candump_line("(1.5) can0 20000080#0000000000000000")
    assert e.is_error_frame
    x = parse_candump_line("(1.5) vcan0 18FECA80#00FF T")
    assert x.is_extended_id and not x.is_rx and x.channel == "vcan0"
    for bad in ("(1.5) can0 123#ABC", "(1.5) can0 800#00", "(1.5) can0 12#00", "(1.5) can0 123##3" + "00" * 9,
                "(1.5) can0 123#" + "00" * 9, "(nan) can0 123#00", "1.5 can0 123#00", "(1.5) can0 123#R9"):
        with pytest.raises(ValueError):
            parse_candump_line(bad)


def _insert(path, at: dict[int, str]) -> None:
    lines = path.read_text().splitlines()
    for n in sorted(at):          # n = the 1-based line number the garbage will have
        lines.insert(n - 1, at[n])
    path.write_text("\n".join(lines) + "\n")


GARBAGE = {
    ".log": {3: "garbage here", 7: "(1.0) can0 123#ABC", 9: "(x) can0 123#00", 12: "\x00\x01\x02 binary"},
    ".csv": {3: "1.0,0x123,0,0,0,8,!!!", 5: "not,a,line", 8: "1.0,0x123,0,0,0,x,AAAA"},
    ".asc": {9: "zzzz garbage", 11: " 0.05 1  141  Rx d 8 00 11"},
    ".trc": {-2: "     99 garbage here x"},
}


@pytest.mark.parametrize("suffix", sorted(GARBAGE))
def test_garbage_lines_are_reported_with_their_line_numbers_and_skipped(tmp_path, suffix):
    sent = frames()
    path = tmp_path / f"g{suffix}"
    write(path, sent)
    at = dict(GARBAGE[suffix])
    if -2 in at:  # relative to the end
        n = len(path.read_text().splitlines()) - 1
        at = {n: at[-2]}
    _insert(path, at)
    problems = []
    got = list(read_frames(path, problems))
    assert len(got) == len(sent)
    assert [p.line for p in problems] == sorted(at)
    lines = path.read_text().splitlines()
    for p in problems:
        assert p.file == str(path) and p.reason
        assert p.text.replace("\\0", "\x00") == lines[p.line - 1].rstrip()[:200]
        assert f"{path}:{p.line}" in str(p)


def test_empty_file_is_a_usage_error(tmp_path):
    for suffix in KNOWN_SUFFIXES:
        p = tmp_path / f"empty{suffix}"
        p.write_bytes(b"")
        with pytest.raises(UsageError, match="empty"):
            read_frames(p, [])


@pytest.mark.parametrize("suffix", KNOWN_SUFFIXES)
def test_wrong_format_under_a_known_suffix_is_a_usage_error_naming_the_file(tmp_path, suffix):
    src = tmp_path / ("src.asc" if suffix == ".log" else "src.log")
    write(src, frames())
    wrong = tmp_path / f"wrong{suffix}"
    shutil.copy(src, wrong)
    problems = []
    with pytest.raises(UsageError) as ei:
        list(read_frames(wrong, problems))
    assert str(wrong) in str(ei.value) and problems
    if suffix not in (".blf", ".mcap"):
        assert f"{wrong}:1" in str(ei.value)  # the first problem's line


def test_unknown_suffix_lists_the_known_ones(tmp_path):
    p = tmp_path / "x.xyz"
    p.write_text("x")
    with pytest.raises(UsageError) as ei:
        read_frames(p, [])
    for s in KNOWN_SUFFIXES:
        assert s in str(ei.value)


def test_missing_file_is_a_usage_error(tmp_path):
    with pytest.raises(UsageError, match="no such file"):
        read_frames(tmp_path / "nope.log", [])


def test_truncated_blf_reads_what_is_there_and_says_so(tmp_path):
    sent = frames()
    path = tmp_path / "t.blf"
    write(path, sent)
    data = path.read_bytes()
    path.write_bytes(data[:-40])
    problems = []
    got = list(read_frames(path, problems))
    assert 0 < len(got) < len(sent) and "truncated" in problems[0].reason


def test_truncated_mcap_via_read_frames(tmp_path):
    from gateway.recording import McapLog
    path = tmp_path / "t.mcap"
    with McapLog(path) as log:
        for m in frames() * 20:
            log.frame(m)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    problems = []
    got = list(read_frames(path, problems))
    assert got and problems and problems[0].offset
