"""python-can file-format plugins for ``.mcap`` (entry points ``can.io.message_writer`` and
``can.io.message_reader``, declared in pyproject.toml), so these work unchanged:

    python -m can.logger -i virtual -c x -f run.mcap
    python -m can.player run.mcap
    can.Logger("run.mcap"), can.LogReader("run.mcap")

The writer is an :class:`~gateway.recording.McapLog` (same layout as the gateway's logs: the
/can/frames topic, header, metadata); the reader yields the /can/frames of any gateway log,
reading up to the damage in a truncated file (the damage is logged as a warning and kept in
``reader.problems``).
"""

from __future__ import annotations

import logging
import os
from typing import Any, Iterator

import can
from can.io.generic import MessageReader, SizedMessageWriter

from gateway.recording.reader import FileProblem, iter_frames
from gateway.recording.writer import McapLog

log = logging.getLogger(__name__)


class McapCanWriter(SizedMessageWriter):
    """A python-can Listener that writes every message to an MCAP file's /can/frames topic.

    Direction: "rx" when ``msg.is_rx`` (the python-can default), else "tx". Extra keyword
    arguments (python-can passes the logger's free options through) are accepted and ignored,
    except ``dbc`` (a DBC path to attach) and ``chunk_size``.
    """

    def __init__(self, file: Any, **kwargs: Any) -> None:
        if not isinstance(file, (str, os.PathLike)):
            raise TypeError("McapCanWriter needs a file path (MCAP needs a seekable binary file it opens itself)")
        opts = {}
        if "chunk_size" in kwargs:
            opts["chunk_size"] = int(kwargs["chunk_size"])
        self.log = McapLog(file, dbc_path=kwargs.get("dbc"), metadata={"writer": "python-can McapCanWriter"},
                           **opts)
        self.file = self.log.file

    def on_message_received(self, msg: can.Message) -> None:
        self.log.frame(msg, "rx" if msg.is_rx else "tx", "bus")

    def file_size(self) -> int:
        try:
            return self.log.file.tell()
        except (OSError, ValueError):
            return os.path.getsize(self.log.path) if os.path.exists(self.log.path) else 0

    def stop(self) -> None:
        self.log.close()
        if self.log.error:
            log.warning("MCAP log %s", self.log.error)


class McapCanReader(MessageReader):
    """Iterates over the /can/frames of an MCAP file as can.Message (timestamps as recorded)."""

    def __init__(self, file: Any, **kwargs: Any) -> None:
        if not isinstance(file, (str, os.PathLike)):
            raise TypeError("McapCanReader needs a file path")
        self.file = file
        self.problems: list[FileProblem] = []

    def __iter__(self) -> Iterator[can.Message]:
        n = 0
        for msg, _direction in iter_frames(self.file, self.problems):
            n += 1
            yield msg
        for p in self.problems:
            log.warning("%s", p)

    def stop(self) -> None:
        pass


__all__ = ["McapCanWriter", "McapCanReader"]
