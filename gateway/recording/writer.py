"""McapLog: the gateway's MCAP recording (every frame, every stage, the DBC and the configuration).

Layout (see /work/shared/design.md, section MCAP):

- header profile ``apugw``, library ``apu-gateway <version>``;
- ``/can/frames``: one JSON message per CAN frame, rx and tx, classic/FD/remote/error,
  log time = the frame's timestamp in ns; the payload is hand-formatted (no json.dumps on
  the hot path) and validates against :data:`gateway.recording.schemas.CAN_FRAME_SCHEMA`;
- JSON topics added with :meth:`McapLog.add_channel` (JSON Schema draft 2020-12), messages
  with :meth:`McapLog.json`, log time = ``t`` in ns;
- attachment ``apu.dbc`` (``application/x-dbc``), metadata ``apugw`` (command line, start_time_unix,
  versions) and ``config`` (each top-level table as a JSON string).

Durability: a chunk is closed and the file flushed at least once per second of log time
(and per second of wall time while frames arrive) and whenever it reaches ``chunk_size``
bytes, so a process killed with SIGKILL leaves every record but those of about the last
second readable by a sequential reader (:mod:`gateway.recording.reader`).

Write errors (ENOSPC, EACCES, EIO, ...) never escape ``frame()``/``json()``: the log enters a
failed state, ``log_errors`` counts every record not written from then on, ``error`` keeps the
first error (path and errno text), and the caller carries on serving the bus.
"""

from __future__ import annotations

import contextlib
import json as _json
import math
import os
import shlex
import sys
import threading
import time
from importlib import metadata as _ilm
from pathlib import Path
from typing import Any, Mapping

import can
from mcap.writer import CompressionType, Writer

from gateway import __version__
from gateway.errors import UsageError
from gateway.recording import schemas
from gateway.sink import Sink

FRAMES_TOPIC = "/can/frames"
PROFILE = "apugw"
LIBRARY = f"apu-gateway {__version__}"
DBC_ATTACHMENT = "apu.dbc"
DBC_MEDIA_TYPE = "application/x-dbc"

_NS = 1_000_000_000
_NO_LOCK = contextlib.nullcontext()
_B = ("false", "true")
_DIRECTIONS = ("rx", "tx")
_TS_SOURCES = ("bus", "recorded", "host")
_MAX_T = 1.8e10  # s: MCAP log times are unsigned 64-bit ns (up to year 2554)


def _version(dist: str) -> str:
    try:
        return _ilm.version(dist)
    except _ilm.PackageNotFoundError:
        return "not installed"


def versions() -> dict[str, str]:
    """Versions of the interpreter and of the libraries that shape a recording."""
    return {
        "python": sys.version.split()[0],
        "python-can": _version("python-can"),
        "cantools": _version("cantools"),
        "numpy": _version("numpy"),
        "mcap": _version("mcap"),
        "apu-gateway": __version__,
    }


def _jsonable(obj: Any) -> Any:
    """`obj` with NaN/inf floats replaced by None and numpy scalars/arrays made plain Python."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy scalar or array
        return _jsonable(obj.tolist())
    return obj


def _default(obj: Any) -> Any:
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")


def dumps(obj: Any) -> bytes:
    """Compact JSON; NaN and infinities become null (JSON has no NaN)."""
    try:
        s = _json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_default)
    except ValueError:  # a NaN or an infinity somewhere: the rare path
        s = _json.dumps(_jsonable(obj), separators=(",", ":"), allow_nan=False, default=_default)
    return s.encode()


class McapLog(Sink):
    """An MCAP recording of a gateway run (a gateway.sink.Sink, with `json_text`).  Also a context manager.

    Not meant to be used from several threads at once without care: calls are serialised by
    a lock; a close() arriving from a signal handler while a write is in progress on the same
    thread is deferred to the end of that write (never re-entering the MCAP writer).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        dbc_path: str | os.PathLike | None = None,
        metadata: Mapping[str, Any] | None = None,
        config: Mapping[str, Any] | None = None,
        *,
        chunk_size: int = 64 * 1024,
        flush_interval_s: float = 1.0,
        compression: str = "zstd",
    ) -> None:
        self.path = Path(path)
        self.log_errors = 0
        self.error: str | None = None
        self.frames_written = 0
        self.messages_written = 0
        self.closed = False
        self._failed = False
        self._busy = False
        self._close_requested = False
        self._lock = threading.Lock()
        self._holder: int | None = None   # the thread holding the lock across records (held())
        self._flush_ns = int(flush_interval_s * _NS)
        self._flush_interval_s = flush_interval_s
        self._channels: dict[str, int] = {}
        self._chan_json: dict[Any, str] = {None: "null"}
        self._suffix: dict[tuple[str, str], str] = {}
        self._frame_templates: dict[tuple, str] = {}
        self._last_flush_ns: int | None = None
        self._last_flush_wall = time.monotonic()

        dbc_bytes = None
        if dbc_path is not None:
            try:
                dbc_bytes = Path(dbc_path).read_bytes()
                dbc_mtime = int(Path(dbc_path).stat().st_mtime * _NS)
            except OSError as exc:
                raise UsageError(f"{dbc_path}: cannot read the DBC to attach: {exc.strerror or exc}") from exc
        try:
            if self.path.parent and not self.path.parent.exists():
                self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        except OSError as exc:
            raise UsageError(
                f"{self.path}: cannot open the log for writing: {exc.strerror or exc} "
                "(give a writable --log PATH)") from exc
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}.get(compression)
        if comp is None:
            self._file.close()
            raise UsageError(f"compression {compression!r}: use zstd, lz4 or none")
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=comp)
            self._writer.start(profile=PROFILE, library=LIBRARY)
            now = time.time_ns()
            if dbc_bytes is not None:
                self._writer.add_attachment(create_time=dbc_mtime, log_time=now, name=DBC_ATTACHMENT,
                                            media_type=DBC_MEDIA_TYPE, data=dbc_bytes)
            # start_time_unix: when the recording began (the trend store's cycle order falls back on it)
            info = {"command": shlex.join(sys.argv), "command_line": shlex.join(sys.argv),
                    "start_time_unix": repr(time.time()), **versions()}
            for k, v in (metadata or {}).items():
                info[str(k)] = v if isinstance(v, str) else dumps(v).decode()
            self._writer.add_metadata("apugw", info)
            if config is not None:
                self._writer.add_metadata("config", {str(k): dumps(v).decode() for k, v in config.items()})
            self._frames_id = self._register(FRAMES_TOPIC, schemas.can_frame())
            self._writer.flush()
            self._file.flush()
        except OSError as exc:
            self._file.close()
            raise UsageError(f"{self.path}: cannot write the log: {exc.strerror or exc}") from exc

    # ------------------------------------------------------------------ channels
    def _register(self, topic: str, schema: Mapping[str, Any]) -> int:
        name = str(schema.get("title") or topic.strip("/").replace("/", "."))
        sid = self._writer.register_schema(name=name, encoding="jsonschema", data=dumps(schema))
        cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self._channels[topic] = cid
        return cid

    def add_channel(self, topic: str, schema: Mapping[str, Any]) -> None:
        """Declare a JSON topic with its JSON Schema (draft 2020-12). Adding a topic twice is an error."""
        if topic in self._channels:
            raise ValueError(f"{topic}: channel already added")
        if self.closed or self._failed:
            self._channels[topic] = -1
            return
        with self._guard():
            self._busy = True
            try:
                self._register(topic, schema)
            except OSError as exc:
                self._channels[topic] = -1
                self._fail(exc)
            finally:
                self._busy = False
        self._after_write()

    @property
    def topics(self) -> tuple[str, ...]:
        return tuple(self._channels)

    # ------------------------------------------------------------------ hot path
    def frame(self, msg: can.Message, direction: str = "rx", ts_source: str = "bus") -> None:
        """Record one CAN frame on /can/frames (log time = msg.timestamp; a non-finite one -> host time)."""
        if self.closed or self._failed:
            if not self.closed:
                self.log_errors += 1
            return
        t = msg.timestamp
        if not 0.0 <= t < _MAX_T:  # NaN (no comparison holds), infinities, or outside MCAP's unsigned ns
            t = time.time()
            ts_source = "host"
        data = msg.data
        key = (msg.arbitration_id, msg.is_extended_id, msg.is_fd, msg.bitrate_switch, msg.error_state_indicator,
               msg.is_remote_frame, msg.is_error_frame, msg.dlc, msg.channel, direction, ts_source)
        try:
            template = self._frame_templates.get(key)
        except TypeError:  # an unhashable channel: format without the cache
            template = self._frame_template(key, keep=False)
        if template is None:
            template = self._frame_template(key)
        payload = (template % (t, data.hex() if data else "")).encode()
        ns = int(t * _NS)
        with self._guard():
            self._busy = True
            try:
                self._writer.add_message(self._frames_id, ns, payload, ns)  # (ends a full chunk itself)
                self.frames_written += 1
                last = self._last_flush_ns
                if last is None:
                    self._last_flush_ns = ns
                elif ns - last >= self._flush_ns or last - ns >= self._flush_ns:
                    self._flush(ns)
                elif self.frames_written & 63 == 0 and (
                        time.monotonic() - self._last_flush_wall >= self._flush_interval_s):
                    self._flush(ns)
            except OSError as exc:
                self._fail(exc)
            finally:
                self._busy = False
        if self._close_requested:
            self.close()

    def _frame_template(self, key: tuple, keep: bool = True) -> str:
        """The /can/frames payload of a frame with these fields, with %r for t and %s for the data's hex.

        Frames repeat the same id, flags, DLC and channel over and over, so everything but the
        time and the data is formatted once per such combination (a bounded cache).
        """
        fid, ext, fd, brs, esi, rtr, err, dlc, ch, direction, ts_source = key
        suffix = self._suffix.get((direction, ts_source))
        if suffix is None:
            suffix = self._make_suffix(direction, ts_source)
        cj = self._chan_json.get(ch) if keep else None
        if cj is None:
            cj = _json.dumps(str(ch))
            if keep:
                self._chan_json[ch] = cj
        template = ('{"t":%%r,"id":%d,"ext":%s,"fd":%s,"brs":%s,"esi":%s,"rtr":%s,"err":%s,"dlc":%d,"data":"%%s",'
                    '"channel":%s%s' % (fid, _B[ext], _B[fd], _B[brs], _B[esi], _B[rtr], _B[err], dlc,
                                        cj.replace("%", "%%"), suffix.replace("%", "%%")))
        if keep:
            if len(self._frame_templates) >= 4096:  # traffic on very many ids: start the cache afresh
                self._frame_templates.clear()
            self._frame_templates[key] = template
        return template

    def _make_suffix(self, direction: str, ts_source: str) -> str:
        if direction not in _DIRECTIONS:
            raise ValueError(f"direction {direction!r}: must be one of {_DIRECTIONS}")
        if ts_source not in _TS_SOURCES:
            raise ValueError(f"ts_source {ts_source!r}: must be one of {_TS_SOURCES}")
        s = self._suffix[(direction, ts_source)] = ',"dir":"%s","ts_src":"%s"}' % (direction, ts_source)
        return s

    def _json_channel(self, topic: str) -> int | None:
        """The channel id for a JSON record on `topic`, or None when the record cannot be written
        (the log is closed, or failed or its channel did: counted in log_errors)."""
        if self.closed or self._failed:
            if not self.closed:
                self.log_errors += 1
            return None
        cid = self._channels.get(topic)
        if cid is None:
            raise ValueError(f"{topic}: no such channel (call add_channel(topic, schema) first)")
        if cid < 0:
            self.log_errors += 1
            return None
        return cid

    def json(self, topic: str, t: float, obj: Mapping[str, Any]) -> None:
        """Record `obj` on `topic` at log time t (s). NaN/inf values are written as null."""
        cid = self._json_channel(topic)
        if cid is None:
            return
        if "t" not in obj:
            obj = {"t": t, **obj}
        self._write(cid, t, dumps(obj))

    def wants(self, topic: str) -> bool:
        """Every record is logged (one not written because the log failed is counted in log_errors)."""
        return True

    def json_text(self, topic: str, t: float, text: str | bytes) -> None:
        """Record a message already serialised as JSON (str, or UTF-8 bytes), an object with "t" first."""
        cid = self._json_channel(topic)
        if cid is None:
            return
        self._write(cid, t, text if type(text) is bytes else text.encode())

    def _write(self, cid: int, t: float, payload: bytes) -> None:
        if not 0.0 <= t < _MAX_T:  # NaN, infinities, or outside MCAP's unsigned ns
            t = time.time()
        ns = int(t * _NS)
        with self._guard():
            self._busy = True
            try:
                self._writer.add_message(cid, ns, payload, ns)
                self.messages_written += 1
                last = self._last_flush_ns
                if last is None:
                    self._last_flush_ns = ns
                elif ns - last >= self._flush_ns or last - ns >= self._flush_ns:
                    self._flush(ns)
            except OSError as exc:
                self._fail(exc)
            finally:
                self._busy = False
        if self._close_requested:
            self.close()

    # ------------------------------------------------------------------ durability
    def _flush(self, ns: int | None) -> None:
        self._writer.flush()  # closes the chunk in progress and flushes the Python buffer
        self._last_flush_ns = ns
        self._last_flush_wall = time.monotonic()

    def flush(self) -> None:
        """Close the chunk in progress and flush it to the OS (e.g. from the caller's 1 Hz tick)."""
        if self.closed or self._failed:
            return
        if self._busy:
            return
        with self._guard():
            self._busy = True
            try:
                self._flush(self._last_flush_ns)
            except OSError as exc:
                self._fail(exc)
            finally:
                self._busy = False

    def _guard(self):
        """The log's lock, or nothing when this thread holds it already (inside held())."""
        return _NO_LOCK if self._holder == threading.get_ident() else self._lock

    @contextlib.contextmanager
    def held(self):
        """Hold the log's lock across many records from this thread (a batch of received frames).

        One acquire per batch instead of one per record: CPython 3.11 reads the monotonic clock
        on every lock acquire, a system call where there is no vDSO (the vcan guest). Other
        threads wait for the batch to end; a close() on this thread waits for it too.
        """
        if self._holder == threading.get_ident():
            yield
            return
        with self._lock:
            self._holder = threading.get_ident()
            try:
                yield
            finally:
                self._holder = None
        if self._close_requested:
            self.close()

    def _fail(self, exc: OSError) -> None:
        self._failed = True
        self.log_errors += 1
        if self.error is None:
            self.error = f"{self.path}: {exc.strerror or exc}" + (f" (errno {exc.errno})" if exc.errno else "")

    @property
    def failed(self) -> bool:
        return self._failed

    @property
    def file(self):
        """The open binary file the log is written to (python-can's writers expose theirs as `file`)."""
        return self._file

    def _after_write(self) -> None:
        if self._close_requested:
            self.close()

    def close(self) -> None:
        """Write the summary and footer and close the file. Idempotent; safe from a signal handler."""
        if self.closed:
            return
        if self._busy or self._holder == threading.get_ident():
            # a signal arrived mid-write (or mid-batch) on this thread: close at the end of that write
            self._close_requested = True
            return
        self.closed = True
        with self._lock:
            try:
                if not self._failed:
                    self._writer.finish()
            except OSError as exc:
                self._fail(exc)
            try:
                self._file.close()
            except OSError as exc:
                if not self._failed:
                    self._fail(exc)

    def __enter__(self) -> "McapLog":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self.closed else ("failed" if self._failed else "open")
        return f"McapLog({str(self.path)!r}, {state}, frames={self.frames_written}, errors={self.log_errors})"
