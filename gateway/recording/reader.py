"""Read gateway MCAP files back, sequentially and tolerant of damage.

A log whose writer was killed has no summary or footer, and its last chunk may be cut
short; a copied or stored file may have corrupted bytes. The functions here read records
one by one from the start (no index needed) with the mcap library's record parsers, yield
everything up to the damage, and report the damage (its byte offset and what was wrong) as a
:class:`FileProblem` in the caller's `problems` list instead of raising. A corrupted chunk
whose record length is intact is skipped and reading resumes after it; a record whose length
runs past the end of the file ends the read (truncation).

    problems = []
    for msg, direction in iter_frames("run.mcap", problems): ...
    for obj in iter_json("run.mcap", "/apu/health", problems): ...
    summary("run.mcap")  # channels, counts, attachments, metadata, problems, complete
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass
from io import BytesIO
from typing import Any, Iterable, Iterator

import can
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema,
                          Statistics)
from mcap.stream_reader import breakup_chunk

from gateway.errors import UsageError

MAGIC = bytes((137, 77, 67, 65, 80, 48, 13, 10))
FRAMES_TOPIC = "/can/frames"


@dataclass
class FileProblem:
    """Something unreadable in an input file: where (line, or byte offset for binary files), what, why."""

    file: str
    line: int | None
    text: str
    reason: str
    offset: int | None = None

    def __str__(self) -> str:
        where = self.file
        if self.line is not None:
            where += f":{self.line}"
        elif self.offset is not None:
            where += f" at byte {self.offset}"
        return f"{where}: {self.reason}" + (f": {self.text!r}" if self.text else "")


_PARSERS = {
    Opcode.HEADER: Header.read,
    Opcode.SCHEMA: Schema.read,
    Opcode.CHANNEL: Channel.read,
    Opcode.ATTACHMENT: Attachment.read,
    Opcode.METADATA: Metadata.read,
    Opcode.STATISTICS: Statistics.read,
    Opcode.FOOTER: Footer.read,
}


def iter_records(path: str | os.PathLike, problems: list[FileProblem] | None = None,
                 state: dict[str, Any] | None = None) -> Iterator[Any]:
    """Yield the file's Header, Schema, Channel, Message, Attachment, Metadata, Statistics and Footer
    records in file order (chunks opened, CRCs checked); damage goes to `problems`.

    `state` (optional dict) receives "complete" (footer and closing magic seen) and "offset"
    (bytes read up to the last good record).
    """
    problems = problems if problems is not None else []
    state = state if state is not None else {}
    state["complete"] = False
    name = str(path)
    try:
        f = open(path, "rb")
        size = os.fstat(f.fileno()).st_size
    except OSError as exc:
        raise UsageError(f"{name}: cannot read: {exc.strerror or exc}") from exc
    with f:
        head = f.read(8)
        if head != MAGIC:
            problems.append(FileProblem(name, None, "", "not an MCAP file (no MCAP magic at the start)"
                                        if len(head) == 8 else "file too short for MCAP", 0))
            state["offset"] = 0
            return
        pos = 8
        state["offset"] = pos
        while True:
            if pos == size:
                problems.append(FileProblem(name, None, "", "file ends without footer "
                                            "(writer killed or file truncated)", pos))
                return
            hdr = f.read(9)
            if len(hdr) < 9:
                problems.append(FileProblem(name, None, "", "truncated record header", pos))
                return
            opcode, length = struct.unpack("<BQ", hdr)
            if pos + 9 + length > size:
                problems.append(FileProblem(name, None, "", f"record (opcode 0x{opcode:02x}, {length} bytes) "
                                            "runs past the end of the file (truncated or corrupted)", pos))
                return
            body = f.read(length)
            here = pos
            pos += 9 + length
            try:
                if opcode == Opcode.CHUNK:
                    chunk = Chunk.read(ReadDataStream(BytesIO(body)))
                    records = breakup_chunk(chunk, validate_crc=True)
                    state["offset"] = pos
                    yield from records
                    continue
                if opcode == Opcode.MESSAGE:
                    rec = Message.read(ReadDataStream(BytesIO(body)), length)
                else:
                    parser = _PARSERS.get(opcode)
                    if parser is None:  # indexes, data end, summary offsets, unknown: not needed here
                        if opcode == 0 or opcode > 0x7F:
                            raise ValueError(f"invalid opcode 0x{opcode:02x}")
                        state["offset"] = pos
                        continue
                    rec = parser(ReadDataStream(BytesIO(body)))
            except Exception as exc:  # noqa: BLE001 - every parse failure means the same: damage here
                problems.append(FileProblem(name, None, "", f"corrupted record (opcode 0x{opcode:02x}): "
                                            f"{type(exc).__name__}: {exc}", here))
                if opcode == 0 or opcode > 0x7F:
                    return  # the record framing itself is garbage: nothing after it can be trusted
                continue
            state["offset"] = pos
            yield rec
            if isinstance(rec, Footer):
                if f.read(8) != MAGIC:
                    problems.append(FileProblem(name, None, "", "closing magic missing after the footer", pos))
                else:
                    state["complete"] = True
                return


def iter_messages(path: str | os.PathLike, problems: list[FileProblem] | None = None,
                  topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
    """Yield (topic, log_time_ns, data) for each message (of `topics`, or all) in file order."""
    wanted = set(topics) if topics is not None else None
    channels: dict[int, str] = {}
    for rec in iter_records(path, problems):
        if isinstance(rec, Message):
            topic = channels.get(rec.channel_id)
            if topic is not None and (wanted is None or topic in wanted):
                yield topic, rec.log_time, rec.data
        elif isinstance(rec, Channel):
            channels[rec.id] = rec.topic


def iter_json(path: str | os.PathLike, topic: str, problems: list[FileProblem] | None = None) -> Iterator[dict]:
    """Yield the decoded JSON objects of `topic` in file order; undecodable messages go to `problems`."""
    problems = problems if problems is not None else []
    for _, log_time, data in iter_messages(path, problems, (topic,)):
        try:
            yield json.loads(data)
        except ValueError as exc:
            problems.append(FileProblem(str(path), None, data[:80].decode("utf-8", "replace"),
                                        f"{topic} message at log time {log_time} ns is not JSON: {exc}"))


def frame_from_json(obj: dict) -> tuple[can.Message, str]:
    """A /can/frames JSON object -> (can.Message, direction). Raises KeyError/ValueError when malformed."""
    data = bytes.fromhex(obj["data"])
    msg = can.Message(
        timestamp=float(obj["t"]),
        arbitration_id=int(obj["id"]),
        is_extended_id=bool(obj["ext"]),
        is_fd=bool(obj.get("fd", False)),
        bitrate_switch=bool(obj.get("brs", False)),
        error_state_indicator=bool(obj.get("esi", False)),
        is_remote_frame=bool(obj.get("rtr", False)),
        is_error_frame=bool(obj.get("err", False)),
        dlc=int(obj.get("dlc", len(data))),
        data=data,
        channel=obj.get("channel"),
        is_rx=obj.get("dir", "rx") == "rx",
        check=False,
    )
    return msg, obj.get("dir", "rx")


def iter_frames(path: str | os.PathLike, problems: list[FileProblem] | None = None
                ) -> Iterator[tuple[can.Message, str]]:
    """Yield (can.Message, "rx"|"tx") for each /can/frames message in file order (timestamps as recorded)."""
    problems = problems if problems is not None else []
    for _, log_time, data in iter_messages(path, problems, (FRAMES_TOPIC,)):
        try:
            yield frame_from_json(json.loads(data))
        except (ValueError, KeyError, TypeError) as exc:
            problems.append(FileProblem(str(path), None, data[:80].decode("utf-8", "replace"),
                                        f"malformed {FRAMES_TOPIC} message at log time {log_time} ns: "
                                        f"{type(exc).__name__}: {exc}"))


def summary(path: str | os.PathLike) -> dict[str, Any]:
    """What a log holds, from a sequential read (works on damaged files):

    {"profile", "library", "complete": bool, "channels": {topic: {"schema", "schema_encoding",
     "message_encoding", "count", "start_ns", "end_ns"}}, "message_count", "attachments": [{"name",
     "media_type", "size"}], "metadata": {name: {key: value}}, "schemas": {topic: parsed JSON schema},
     "problems": [str]}
    """
    problems: list[FileProblem] = []
    state: dict[str, Any] = {}
    out: dict[str, Any] = {"path": str(path), "profile": None, "library": None, "channels": {},
                           "message_count": 0, "attachments": [], "metadata": {}, "schemas": {}}
    schemas: dict[int, Schema] = {}
    channels: dict[int, dict[str, Any]] = {}
    for rec in iter_records(path, problems, state):
        if isinstance(rec, Message):
            ch = channels.get(rec.channel_id)
            if ch is None:
                continue
            ch["count"] += 1
            out["message_count"] += 1
            if ch["start_ns"] is None or rec.log_time < ch["start_ns"]:
                ch["start_ns"] = rec.log_time
            if ch["end_ns"] is None or rec.log_time > ch["end_ns"]:
                ch["end_ns"] = rec.log_time
        elif isinstance(rec, Channel):
            if rec.id in channels:
                continue
            sch = schemas.get(rec.schema_id)
            channels[rec.id] = {"topic": rec.topic, "schema": sch.name if sch else None,
                                "schema_encoding": sch.encoding if sch else None,
                                "message_encoding": rec.message_encoding, "count": 0,
                                "start_ns": None, "end_ns": None}
            if sch is not None and sch.encoding == "jsonschema":
                try:
                    out["schemas"][rec.topic] = json.loads(sch.data)
                except ValueError:
                    problems.append(FileProblem(str(path), None, "", f"schema of {rec.topic} is not JSON"))
        elif isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Header):
            out["profile"], out["library"] = rec.profile, rec.library
        elif isinstance(rec, Attachment):
            out["attachments"].append({"name": rec.name, "media_type": rec.media_type, "size": len(rec.data),
                                       "data": rec.data})
        elif isinstance(rec, Metadata):
            out["metadata"][rec.name] = dict(rec.metadata)
    out["channels"] = {c.pop("topic"): c for c in channels.values()}
    out["complete"] = state.get("complete", False)
    out["readable_bytes"] = state.get("offset", 0)
    out["problems"] = [str(p) for p in problems]
    return out


__all__ = ["FileProblem", "iter_records", "iter_messages", "iter_json", "iter_frames", "frame_from_json",
           "summary", "schema_violations"]


def schema_violations(path: str | os.PathLike, limit: int = 10) -> dict[str, list[str]]:
    """topic -> up to `limit` messages (described) that do not validate against the channel's JSON Schema.

    Needs the `jsonschema` package (a test dependency). An empty dict means every JSON message of
    every channel validates. Damage in the file is reported under the key "(file)".
    """
    import jsonschema  # test-time dependency, imported only here

    problems: list[FileProblem] = []
    validators: dict[int, Any] = {}
    schemas_by_id: dict[int, Schema] = {}
    topics: dict[int, str] = {}
    out: dict[str, list[str]] = {}
    for rec in iter_records(path, problems):
        if isinstance(rec, Schema):
            schemas_by_id[rec.id] = rec
        elif isinstance(rec, Channel) and rec.id not in topics:
            topics[rec.id] = rec.topic
            sch = schemas_by_id.get(rec.schema_id)
            if sch is not None and sch.encoding == "jsonschema":
                validators[rec.id] = jsonschema.Draft202012Validator(json.loads(sch.data))
        elif isinstance(rec, Message) and rec.channel_id in validators:
            try:
                obj = json.loads(rec.data)
                err = next(iter(validators[rec.channel_id].iter_errors(obj)), None)
                what = None if err is None else f"{'/'.join(map(str, err.path)) or '(root)'}: {err.message}"
            except ValueError as exc:
                what = f"not JSON: {exc}"
            if what is not None:
                lst = out.setdefault(topics[rec.channel_id], [])
                if len(lst) < limit:
                    lst.append(f"log time {rec.log_time} ns: {what}")
    if problems:
        out["(file)"] = [str(p) for p in problems]
    return out
