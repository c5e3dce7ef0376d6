"""FoxgloveSink: the pipeline's records served live, beside the MCAP log (the shell tees both).

A pipeline sink (gateway.sink.Sink): `frame`, `add_channel`, `json`, `json_text`, `wants`. Each
topic the pipeline registers becomes a Foxglove channel with the same JSON Schema (its title is
the schema name, as in the MCAP file); /can/frames and the extra live channels
(gateway.liveview.channels) are added here. Messages carry log time = the record's frame time
in ns, so a live view and the file of the same run agree.

The bus loop must never wait on a viewer and must lose nothing: a record is built only for a
channel a client subscribed to (the SDK's `has_sinks`), handed to the SDK's non-blocking
`log`, and any error of the SDK is counted (ServeCounts.serve_errors), never raised into the
pipeline (the record has already gone to the log before: the Tee calls the log first).
"""

from __future__ import annotations

import json
import math
import time

from gateway.contract import ECU_MESSAGES
from gateway.liveview import channels as live
from gateway.recording import schemas
from gateway.recording.writer import dumps
from gateway.sink import Sink

_NS = 1_000_000_000
_MAX_T = (2 ** 64 - 1) / _NS


def _ns(t) -> int | None:
    """Log time in ns of a frame time in s (None: not representable, the SDK then takes its clock)."""
    return int(t * _NS) if isinstance(t, (int, float)) and 0.0 <= t < _MAX_T else None


class FoxgloveSink(Sink):
    """Serves every record it is given on `server` (a LiveViewServer)."""

    def __init__(self, server, db):
        self.server = server
        self.counts = server.counts
        self._fox = server.foxglove
        self._ctx = server.context
        self._channels: dict = {}          # topic -> the SDK's BaseChannel (JSON)
        self._frames = self._json_channel("/can/frames", schemas.can_frame())
        self._faults = self._json_channel(live.FAULT_EVENTS_TOPIC, live.fault_event_schema())
        self._ecu: dict[tuple[int, bool], tuple] = {}   # (id, ext) -> (channel, message name, signal names)
        from gateway.codec.decode import FastDecoder
        self._decoder = FastDecoder(db, names=set(ECU_MESSAGES))
        for name in ECU_MESSAGES:
            m = db.get_message_by_name(name)
            ch = self._json_channel(live.ECU_PREFIX + name, live.ecu_message_schema(m))
            self._ecu[(m.frame_id, m.is_extended_frame)] = (ch, tuple(s.name for s in m.signals))
        from foxglove.channels import LogChannel
        from foxglove.messages import Log, LogLevel, Timestamp
        self._log_channel = LogChannel(live.EVENTS_TOPIC, context=self._ctx)
        self._Log, self._Timestamp = Log, Timestamp
        self._levels = {live.LOG_INFO: LogLevel.Info, live.LOG_WARNING: LogLevel.Warning,
                        live.LOG_ERROR: LogLevel.Error}

    def _json_channel(self, topic: str, schema: dict):
        fox = self._fox
        sch = fox.Schema(name=str(schema.get("title") or topic.strip("/").replace("/", ".")),
                         encoding="jsonschema", data=dumps(schema))
        # the channel's raw log (bytes, log time): Channel.log's type dispatch costs ~3 us a call
        ch = fox.Channel(topic, schema=sch, message_encoding="json", context=self._ctx).base
        self._channels[topic] = ch
        return ch

    # -- the pipeline's sink interface ----------------------------------------------------------
    def add_channel(self, topic: str, schema: dict) -> None:
        if topic == live.EVENTS_TOPIC or topic in self._channels:
            return  # /gateway/events is served as foxglove.Log (made in __init__)
        self._json_channel(topic, schema)

    def wants(self, topic: str) -> bool:
        return True

    def frame(self, msg, direction: str = "rx", ts_source: str = "bus") -> None:
        try:
            if self._frames.has_sinks():
                t = msg.timestamp
                if _ns(t) is None:                   # as the MCAP log: a frame time it cannot store
                    rec = live.frame_record(msg, direction, "host")
                    rec["t"] = t = time.time()
                else:
                    rec = live.frame_record(msg, direction, ts_source)
                self._send(self._frames, t, dumps(rec))
            ecu = self._ecu.get((msg.arbitration_id, msg.is_extended_id))  # (any direction: the bench ECU sends)
            if ecu is not None and ecu[0].has_sinks():
                fields = self._decoder.decode_fields((msg.arbitration_id, msg.is_extended_id), msg.data)
                values = None if fields is None or fields[3] is not None else fields[1]
                self._send(ecu[0], msg.timestamp, dumps(live.ecu_record(msg.timestamp, ecu[1], values)))
        except Exception:
            self.counts.serve_errors += 1

    def json_text(self, topic: str, t: float, text) -> None:
        if topic == live.EVENTS_TOPIC or topic == "/apu/health":   # they need the record's fields
            self.json(topic, t, json.loads(text))
            return
        try:
            ch = self._channels.get(topic)
            if ch is not None and ch.has_sinks():
                self._send(ch, t, text if type(text) is bytes else text.encode())
        except Exception:
            self.counts.serve_errors += 1

    def json(self, topic: str, t: float, obj: dict) -> None:
        try:
            if topic == live.EVENTS_TOPIC:
                self._event(obj)
                return
            ch = self._channels.get(topic)
            if ch is not None and ch.has_sinks():
                self._send(ch, t, dumps(obj if "t" in obj else {"t": t, **obj}))
            if topic == "/apu/health" and self._faults.has_sinks():
                rec = live.fault_event_record(obj)
                if rec is not None:
                    self._send(self._faults, rec["t"], dumps(rec))
        except Exception:
            self.counts.serve_errors += 1

    # -- helpers ----------------------------------------------------------------------------------
    def _send(self, channel, t, payload: bytes) -> None:
        channel.log(payload, _ns(t))
        self.counts.served += 1

    def _event(self, obj: dict) -> None:
        if not self._log_channel.has_sinks():
            return
        t, level, text = live.log_fields(obj)
        ns = _ns(t)
        if ns is None or not math.isfinite(t):
            ns = time.time_ns()
        stamp = self._Timestamp(sec=ns // _NS, nsec=ns % _NS)
        self._log_channel.log(self._Log(timestamp=stamp, level=self._levels[level], message=text, name="apugw"),
                              log_time=ns)
        self.counts.served += 1
