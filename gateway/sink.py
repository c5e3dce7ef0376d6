"""Sink: where the pipeline's output goes, declared as python-can declares `can.Listener`.

A python-can Listener is an abstract base class with one abstract method (`on_message_received`)
and defaults for the rest; a bus hands it messages, it keeps them (a file, a buffer, a printer).
A Sink is the same for the pipeline: it hands a sink every frame, received and sent, and the
records of every stage, and the sink keeps them (an MCAP file, a live view, memory):

    sink.add_channel(topic, schema)            once per JSON topic, before its first record
    sink.frame(msg, direction, ts_source)      every CAN frame, "rx" or "tx", first of all
    sink.json(topic, t, obj)                   a record (a dict of plain values) at frame time t
    sink.wants(topic) -> bool                  False: the pipeline does not build that topic's
                                               per-step records at all (default True)

and optionally

    sink.json_text(topic, t, text)             the per-step records (STEP_TOPICS)
                                               as ready JSON text (str or UTF-8 bytes, made by
                                               gateway.recording.jsontext: the same record) for a
                                               sink that writes text anyway (the MCAP log)

`json_text` is not declared here: the pipeline looks for it (getattr) and hands text only to a
sink that has it. A sink need not subclass Sink (the pipeline calls the methods, it does not check
the type), as a callable is enough for a python-can Notifier; subclassing gives the defaults and
makes the contract explicit.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import can

# the records written at every estimator step: built only for a sink that wants them
STEP_TOPICS = ("/apu/measurement", "/apu/estimate", "/apu/innovation", "/apu/posterior")


class Sink(ABC):
    """The pipeline's output: every frame and every record (see the module docstring)."""

    @abstractmethod
    def frame(self, msg: can.Message, direction: str = "rx", ts_source: str = "bus") -> None:
        """Keep one CAN frame. direction: "rx" | "tx"; ts_source: "bus" | "recorded" | "host"."""

    @abstractmethod
    def json(self, topic: str, t: float, obj: dict) -> None:
        """Keep one record of `topic` at frame time t (s)."""

    def add_channel(self, topic: str, schema: dict) -> None:  # noqa: B027 (an optional hook)
        """Declare a JSON topic and its JSON Schema (draft 2020-12) before its first record."""

    def wants(self, topic: str) -> bool:
        """Whether records of `topic` are wanted (False: the pipeline need not build them)."""
        return True


def sink_wants(sink, topic: str) -> bool:
    """Whether `sink` takes records of `topic` (a sink without `wants` takes everything)."""
    wants = getattr(sink, "wants", None)
    return wants is None or bool(wants(topic))


class CollectingSink(Sink):
    """A sink that keeps what it is given in memory (tests, evaluation)."""

    def __init__(self, keep_frames: bool = True, topics: set[str] | None = None):
        self.frames: list[tuple[can.Message, str]] = []
        self.records: dict[str, list[dict]] = {}
        self.schemas: dict[str, dict] = {}
        self.keep_frames = keep_frames
        self.topics = topics
        self.frame_count = 0

    def frame(self, msg: can.Message, direction: str = "rx", ts_source: str = "bus") -> None:
        self.frame_count += 1
        if self.keep_frames:
            self.frames.append((msg, direction))

    def add_channel(self, topic: str, schema: dict) -> None:
        self.schemas[topic] = schema

    def wants(self, topic: str) -> bool:
        return self.topics is None or topic in self.topics

    def json(self, topic: str, t: float, obj: dict) -> None:
        if self.topics is None or topic in self.topics:
            self.records.setdefault(topic, []).append(obj)
