"""Read CAN frames from recorded logs of any common format, naming every unreadable line.

    problems: list[FileProblem] = []
    for msg in read_frames("run.log", problems): ...

Formats (by suffix): .mcap (gateway logs), .log (candump -L / python-can), .asc (Vector ASCII),
.blf (Vector binary), .trc (PEAK), .csv (python-can). Timestamps are kept as recorded.

Every line that cannot be read becomes a FileProblem(file, line, text, reason) and is skipped;
the rest of the file is still read. An empty file, a file in which nothing is readable (e.g. the
wrong format under a known suffix) or an unknown suffix is a UsageError naming the file (and the
first problem's line). .log and .csv are parsed here line by line (python-can's readers raise on,
or silently mis-read, garbage); .asc and .trc use python-can's readers driven one line at a time,
with their per-line parsers wrapped so a bad line is reported with its number instead of ending
the read; .blf uses python-can's reader (binary: damage ends the read, with a problem).
"""

from __future__ import annotations

import base64
import binascii
import os
import re
from pathlib import Path
from typing import Callable, Iterator

import can

from gateway.errors import UsageError
from gateway.recording.reader import FileProblem, iter_frames

KNOWN_SUFFIXES = (".mcap", ".log", ".asc", ".blf", ".trc", ".csv")
MAX_PROBLEMS = 1000          # problems kept per file; the rest are counted in one last entry
GIVE_UP_AFTER = 200          # consecutive unreadable lines before any frame was read: wrong format

CAN_ERR_FLAG = 0x20000000
CAN_RTR_FLAG = 0x40000000
CANFD_BRS = 0x01
CANFD_ESI = 0x02
FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))


class _Collector:
    """Appends problems to the caller's list (up to MAX_PROBLEMS) and decides when a file is hopeless."""

    def __init__(self, file: str, problems: list[FileProblem]) -> None:
        self.file = file
        self.problems = problems
        self.first: FileProblem | None = None
        self.count = 0
        self.frames = 0
        self.consecutive = 0

    def add(self, line: int | None, text: str, reason: str, offset: int | None = None) -> None:
        self.count += 1
        self.consecutive += 1
        p = FileProblem(self.file, line, text.rstrip("\r\n")[:200], reason, offset)
        if self.first is None:
            self.first = p
        if self.count <= MAX_PROBLEMS:
            self.problems.append(p)
        elif self.count == MAX_PROBLEMS + 1:
            self.problems.append(FileProblem(self.file, None, "", f"more than {MAX_PROBLEMS} problems; "
                                             "the rest are not listed"))

    def ok(self) -> None:
        self.frames += 1
        self.consecutive = 0

    def hopeless(self) -> bool:
        return self.frames == 0 and self.consecutive >= GIVE_UP_AFTER


def read_frames(path: str | os.PathLike, problems: list[FileProblem] | None = None) -> Iterator[can.Message]:
    """Frames of a recorded log in file order. Raises UsageError at once for a missing, empty or
    unknown-suffix file, and at the end of iteration if no frame at all could be read."""
    p = Path(path)
    problems = problems if problems is not None else []
    suffix = p.suffix.lower()
    if suffix not in _READERS:
        raise UsageError(f"{p}: unknown log format {suffix or '(no suffix)'!r}; known: {', '.join(KNOWN_SUFFIXES)}")
    if not p.is_file():
        raise UsageError(f"{p}: no such file")
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise UsageError(f"{p}: cannot read: {exc.strerror}") from exc
    if size == 0:
        raise UsageError(f"{p}: the file is empty (no CAN frames to read)")
    return _checked(p, _READERS[suffix], _Collector(str(p), problems))


def _checked(p: Path, reader: Callable[[Path, _Collector], Iterator[can.Message]], col: _Collector
             ) -> Iterator[can.Message]:
    for msg in reader(p, col):
        col.ok()
        yield msg
    if col.frames == 0:
        first = f"; first problem: {col.first}" if col.first else ""
        raise UsageError(f"{p}: no CAN frame could be read (is it really a {p.suffix} file?){first}")


# ---------------------------------------------------------------------------- .mcap
def _read_mcap(p: Path, col: _Collector) -> Iterator[can.Message]:
    mine: list[FileProblem] = []
    for msg, _direction in iter_frames(p, mine):
        while mine:
            q = mine.pop(0)
            col.add(q.line, q.text, q.reason, q.offset)
        yield msg
    for q in mine:
        col.add(q.line, q.text, q.reason, q.offset)


# ---------------------------------------------------------------------------- text files
def _lines(p: Path, col: _Collector) -> Iterator[tuple[int, str]]:
    try:
        fh = open(p, encoding="utf-8", errors="replace", newline=None)
    except OSError as exc:
        raise UsageError(f"{p}: cannot read: {exc.strerror}") from exc
    with fh:
        for n, line in enumerate(fh, 1):
            if "\x00" in line:
                col.add(n, line.replace("\x00", "\\0"), "binary data in a text log")
                if col.hopeless():
                    return
                continue
            yield n, line


_LOG_RE = re.compile(r"^\((?P<ts>[^)]*)\)\s+(?P<ch>\S+)\s+(?P<frame>\S+)(?:\s+(?P<dir>[RTrt]))?$")
_HEX_RE = re.compile(r"^(?:[0-9A-Fa-f]{2})*$")


def parse_candump_line(line: str) -> can.Message:
    """One `candump -L` line `(ts) iface ID#DATA`, `ID##<flags>DATA` (FD), `ID#R[len]` (remote),
    error frames by CAN_ERR_FLAG in the id; python-can's optional trailing R/T direction.
    Raises ValueError saying what is wrong."""
    m = _LOG_RE.match(line.strip())
    if not m:
        raise ValueError("not a candump -L line '(timestamp) interface ID#DATA'")
    try:
        ts = float(m["ts"])
    except ValueError:
        raise ValueError(f"timestamp {m['ts']!r} is not a number") from None
    if ts != ts or ts in (float("inf"), float("-inf")):
        raise ValueError(f"timestamp {m['ts']!r} is not finite")
    frame = m["frame"]
    if "#" not in frame:
        raise ValueError("frame has no '#' between id and data")
    id_s, data_s = frame.split("#", 1)
    if len(id_s) not in (3, 8) or not re.fullmatch(r"[0-9A-Fa-f]+", id_s):
        raise ValueError(f"id {id_s!r} must be 3 (standard) or 8 (extended) hex digits")
    can_id = int(id_s, 16)
    extended = len(id_s) == 8
    if not extended and can_id > 0x7FF:
        raise ValueError(f"standard id {id_s} is above 7FF")
    is_fd = brs = esi = remote = False
    dlc = None
    if data_s.startswith("#"):
        if len(data_s) < 2 or data_s[1] not in "0123456789abcdefABCDEF":
            raise ValueError("CAN FD frame '##' must be followed by one hex flags digit")
        is_fd = True
        flags = int(data_s[1], 16)
        brs, esi = bool(flags & CANFD_BRS), bool(flags & CANFD_ESI)
        data_s = data_s[2:]
    elif data_s[:1] in ("R", "r"):
        remote = True
        rest = data_s[1:]
        if rest and not (rest.isdigit() and int(rest) <= 8):
            raise ValueError(f"remote frame length {rest!r} must be 0..8")
        dlc = int(rest) if rest else 0
        data_s = ""
    if not _HEX_RE.match(data_s):
        raise ValueError(f"data {data_s!r} is not an even number of hex digits")
    data = bytes.fromhex(data_s)
    if is_fd and len(data) not in FD_LENGTHS:
        raise ValueError(f"{len(data)} data bytes is not a CAN FD length")
    if not is_fd and len(data) > 8:
        raise ValueError(f"{len(data)} data bytes in a classic frame (at most 8; '##' marks CAN FD)")
    channel: int | str = int(m["ch"]) if m["ch"].isdigit() else m["ch"]
    is_rx = (m["dir"] or "R").upper() == "R"
    if extended and can_id & CAN_ERR_FLAG:
        return can.Message(timestamp=ts, is_error_frame=True, arbitration_id=can_id & 0x1FFFFFFF,
                           is_extended_id=True, data=data, dlc=len(data), channel=channel, is_rx=is_rx)
    if extended and can_id & ~0x1FFFFFFF:
        raise ValueError(f"extended id {id_s} has flag bits set other than the error flag")
    return can.Message(timestamp=ts, arbitration_id=can_id, is_extended_id=extended, is_remote_frame=remote,
                       is_fd=is_fd, bitrate_switch=brs, error_state_indicator=esi,
                       dlc=dlc if remote else len(data), data=None if remote else data, channel=channel,
                       is_rx=is_rx)


def _read_log(p: Path, col: _Collector) -> Iterator[can.Message]:
    for n, line in _lines(p, col):
        if not line.strip():
            continue
        try:
            msg = parse_candump_line(line)
        except ValueError as exc:
            col.add(n, line, str(exc))
            if col.hopeless():
                return
            continue
        yield msg


CSV_HEADER = "timestamp,arbitration_id,extended,remote,error,dlc,data"


def parse_csv_line(line: str) -> can.Message:
    """One line of python-can's CSV format (timestamp,0xID,ext,remote,error,dlc,base64 data)."""
    cols = line.strip().split(",")
    if len(cols) != 7:
        raise ValueError(f"{len(cols)} columns, expected 7 ({CSV_HEADER})")
    ts_s, id_s, ext_s, rtr_s, err_s, dlc_s, data_s = cols
    try:
        ts = float(ts_s)
    except ValueError:
        raise ValueError(f"timestamp {ts_s!r} is not a number") from None
    if ts != ts or abs(ts) == float("inf"):
        raise ValueError(f"timestamp {ts_s!r} is not finite")
    try:
        can_id = int(id_s, 16)
    except ValueError:
        raise ValueError(f"arbitration_id {id_s!r} is not hex") from None
    for name, v in (("extended", ext_s), ("remote", rtr_s), ("error", err_s)):
        if v not in ("0", "1"):
            raise ValueError(f"{name} {v!r} must be 0 or 1")
    if not dlc_s.isdigit() or int(dlc_s) > 64:
        raise ValueError(f"dlc {dlc_s!r} must be 0..64")
    try:
        data = base64.b64decode(data_s, validate=True)
    except (binascii.Error, ValueError):
        raise ValueError(f"data {data_s[:20]!r} is not base64") from None
    ext = ext_s == "1"
    if can_id > (0x1FFFFFFF if ext else 0x7FF):
        raise ValueError(f"arbitration_id {id_s} out of range for a {'extended' if ext else 'standard'} id")
    remote = rtr_s == "1"
    if not remote and len(data) != int(dlc_s):
        raise ValueError(f"dlc {dlc_s} but {len(data)} data bytes")
    return can.Message(timestamp=ts, arbitration_id=can_id, is_extended_id=ext, is_remote_frame=remote,
                       is_error_frame=err_s == "1", dlc=int(dlc_s), data=None if remote else data,
                       is_fd=len(data) > 8)


def _read_csv(p: Path, col: _Collector) -> Iterator[can.Message]:
    first = True
    for n, line in _lines(p, col):
        if not line.strip():
            continue
        if first:
            first = False
            if line.strip().replace(" ", "") == CSV_HEADER:
                continue
            col.add(n, line, f"missing python-can CSV header line '{CSV_HEADER}'")
        try:
            msg = parse_csv_line(line)
        except ValueError as exc:
            col.add(n, line, str(exc))
            if col.hopeless():
                return
            continue
        yield msg


class _Feeder:
    """A text file handed to a python-can reader one line at a time, so we know each line's number."""

    def __init__(self, lines: Iterator[tuple[int, str]], check: Callable[[int, str], None] | None = None) -> None:
        self._lines = lines
        self._check = check
        self.lineno = 0
        self.line = ""

    def __iter__(self) -> "_Feeder":
        return self

    def __next__(self) -> str:
        n, line = next(self._lines)
        self.lineno, self.line = n, line
        if self._check is not None:
            self._check(n, line)
        return line

    def readline(self) -> str:
        try:
            return next(self)
        except StopIteration:
            return ""

    def close(self) -> None:
        pass


_ASC_OK = re.compile(
    r"^(?://|date\s|base\s+(?:hex|dec)\b|(?:no\s+)?internal\s+events\s+logged|begin\s+triggerblock"
    r"|end\s+triggerblock|\d+(?:\.\d+)?\s)", re.IGNORECASE)


def _read_asc(p: Path, col: _Collector) -> Iterator[can.Message]:
    from can.io.asc import ASCReader

    def check(n: int, line: str) -> None:
        s = line.strip()
        if s and not _ASC_OK.match(s):
            col.add(n, line, "not an ASC line (header keyword, comment or 'timestamp channel ...' event)")

    feeder = _Feeder(_lines(p, col), check)
    reader = ASCReader(feeder)

    def wrap(fn):
        def safe(line: str, kwargs: dict):
            try:
                msg = fn(line, kwargs)
            except Exception as exc:  # noqa: BLE001 - python-can raises Index/Value/Key errors on garbage
                col.add(feeder.lineno, feeder.line, f"unreadable ASC frame: {type(exc).__name__}: {exc}")
                return None
            if msg is not None and not (msg.is_remote_frame or msg.is_error_frame) and len(msg.data) != msg.dlc:
                col.add(feeder.lineno, feeder.line, f"dlc {msg.dlc} but {len(msg.data)} data bytes")
                return None
            return msg
        return safe

    def safe_date(s: str) -> float:
        try:
            return ASCReader._datetime_to_timestamp(s)
        except Exception:  # noqa: BLE001
            col.add(feeder.lineno, feeder.line, "unreadable date in the ASC header; timestamps are kept "
                    "relative to the start of the measurement")
            return 0.0

    reader._process_classic_can_frame = wrap(reader._process_classic_can_frame)
    reader._process_fd_can_frame = wrap(reader._process_fd_can_frame)
    reader._datetime_to_timestamp = safe_date
    try:
        for msg in reader:
            yield msg
            if col.hopeless():
                return
    except Exception as exc:  # noqa: BLE001
        col.add(feeder.lineno, feeder.line, f"ASC reader stopped: {type(exc).__name__}: {exc}")


# PEAK record types that are not CAN data frames (status, error counter, error, event; v1.0 bus info)
_TRC_NON_FRAME = frozenset(("ST", "EC", "ER", "EV", "Warng", "Error", "FFFFFFFF"))


def _read_trc(p: Path, col: _Collector) -> Iterator[can.Message]:
    from can.io.trc import TRCReader

    feeder = _Feeder(_lines(p, col))
    reader = TRCReader(feeder)

    def parse_line(line: str):
        try:
            cols = tuple(line.split(maxsplit=reader._num_columns))
            msg = reader._parse_cols(cols)
        except Exception as exc:  # noqa: BLE001
            col.add(feeder.lineno, feeder.line, f"unreadable TRC line: {type(exc).__name__}: {exc}")
            return None
        if msg is None:
            if not _TRC_NON_FRAME.intersection(cols[:8]):
                col.add(feeder.lineno, feeder.line, "not a TRC frame line")
            return None
        if msg.dlc is not None and msg.data is not None and not msg.is_remote_frame \
                and len(msg.data) != msg.dlc and not msg.is_fd:
            col.add(feeder.lineno, feeder.line, f"dlc {msg.dlc} but {len(msg.data)} data bytes")
            return None
        if col.hopeless():
            raise StopIteration
        return msg

    reader._parse_line = parse_line
    try:
        for msg in reader:
            yield msg
    except Exception as exc:  # noqa: BLE001 - header errors (no start time, no columns, version)
        col.add(feeder.lineno, feeder.line, f"TRC reader stopped: {type(exc).__name__}: {exc}")


def _read_blf(p: Path, col: _Collector) -> Iterator[can.Message]:
    from can.io.blf import BLFReader

    try:
        reader = BLFReader(str(p))
    except Exception as exc:  # noqa: BLE001
        col.add(None, "", f"not a BLF file: {type(exc).__name__}: {exc}", 0)
        return
    n = 0
    try:
        with reader:
            for msg in reader:
                n += 1
                yield msg
    except Exception as exc:  # noqa: BLE001 - truncated or corrupted object
        col.add(None, "", f"BLF reader stopped (truncated or corrupted object): {type(exc).__name__}: {exc}")
        return
    # python-can stops silently at a cut-off object: compare with what the header promised
    size = p.stat().st_size
    if reader.file_size and size < reader.file_size:
        col.add(None, "", f"truncated: {size} of {reader.file_size} bytes the BLF header announces; "
                f"{n} frames read, the rest is lost", size)
    elif reader.object_count and n < reader.object_count and reader.object_count < 2**31:
        pass  # object_count counts all objects (containers, events), not frames: not a reliable check


_READERS: dict[str, Callable[[Path, _Collector], Iterator[can.Message]]] = {
    ".mcap": _read_mcap, ".log": _read_log, ".asc": _read_asc, ".blf": _read_blf, ".trc": _read_trc,
    ".csv": _read_csv,
}

__all__ = ["FileProblem", "read_frames", "KNOWN_SUFFIXES", "parse_candump_line", "parse_csv_line"]
