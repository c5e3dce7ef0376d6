"""Sinks the shell hands to the pipeline: tee to several, and a recorder of the diagnosis timeline.

Each is a gateway.sink.Sink. A sink with `json_text` (the MCAP log, the live view, the timeline)
gets the per-step records as ready JSON text; any other gets them as dicts.
"""

from __future__ import annotations

import json as _json

from gateway.sink import STEP_TOPICS, Sink, sink_wants as _wants


class TeeSink(Sink):
    """Pass every call to each of several sinks (e.g. the MCAP log and a timeline recorder).

    The Tee takes ready JSON text (has `json_text`) only when every sink in it that wants a
    per-step topic takes text too; with one sink that takes dicts among them the pipeline builds
    dicts for all, and a text sink gets the dict through its `json` (it serialises it once): a
    record is never made as text and parsed back into a dict for a neighbour.
    """

    def __init__(self, *sinks):
        self.sinks = [s for s in sinks if s is not None]
        if all(getattr(s, "json_text", None) is not None or not any(_wants(s, t) for t in STEP_TOPICS)
               for s in self.sinks) and any(getattr(s, "json_text", None) is not None for s in self.sinks):
            self._text_sinks = [s for s in self.sinks if getattr(s, "json_text", None) is not None]
            self.json_text = self._json_text

    def wants(self, topic):
        return any(_wants(s, topic) for s in self.sinks)

    def _json_text(self, topic, t, text):
        for s in self._text_sinks:
            s.json_text(topic, t, text)

    def frame(self, msg, direction="rx", ts_source="bus"):
        for s in self.sinks:
            s.frame(msg, direction, ts_source)

    def add_channel(self, topic, schema):
        for s in self.sinks:
            s.add_channel(topic, schema)

    def json(self, topic, t, obj):
        for s in self.sinks:
            s.json(topic, t, obj)


class NullSink(Sink):
    """Keeps nothing (a run without a log file)."""

    def wants(self, topic):
        return False

    def frame(self, msg, direction="rx", ts_source="bus"):
        pass

    def add_channel(self, topic, schema):
        pass

    def json(self, topic, t, obj):
        pass


class TimelineSink(Sink):
    """Keeps the diagnosis timeline: fault-code events from /apu/health and gateway events."""

    TOPICS = ("/apu/health", "/gateway/events", "/apu/posterior")

    def __init__(self):
        self.health: list[dict] = []
        self.events: list[dict] = []
        self._last_posterior: dict | None = None
        self._last_posterior_text: str | None = None

    @property
    def last_posterior(self) -> dict | None:
        """The latest /apu/posterior record (decoded from its text on demand: it is kept at every step)."""
        if self._last_posterior_text is not None:
            self._last_posterior = _json.loads(self._last_posterior_text)
            self._last_posterior_text = None
        return self._last_posterior

    def wants(self, topic):
        return topic in self.TOPICS

    def json_text(self, topic, t, text):
        if topic == "/apu/posterior":
            self._last_posterior_text = text
        elif topic in self.TOPICS:
            self.json(topic, t, _json.loads(text))

    def frame(self, msg, direction="rx", ts_source="bus"):
        pass

    def add_channel(self, topic, schema):
        pass

    def json(self, topic, t, obj):
        if topic == "/apu/health":
            self.health.append(obj)
        elif topic == "/gateway/events":
            self.events.append(obj)
        elif topic == "/apu/posterior":
            self._last_posterior, self._last_posterior_text = obj, None

    def lines(self, t0: float = 0.0, extra: list[tuple[float, str]] = ()) -> list[str]:
        """Human-readable timeline, times relative to t0; `extra` adds (t, text) lines (forecasts)."""
        out = []
        items = [(h["t"], "health", h) for h in self.health] + [(e["t"], "event", e) for e in self.events]
        items += [(t, "text", text) for t, text in extra]
        items.sort(key=lambda x: x[0])
        for t, kind, rec in items:
            rel = t - t0
            if kind == "health":
                ev = rec.get("event")
                if ev:
                    out.append(f"{rel:9.2f} s  fault {ev['kind']:7s} {ev['fault']:18s} SPN {ev['spn']} FMI {ev['fmi']} "
                               f"OC {ev['occurrence_count']}  (health {rec['health_state']})")
                else:
                    out.append(f"{rel:9.2f} s  health {rec['health_state']}  (decision {rec['decision']})")
            elif kind == "text":
                out.append(f"{rel:9.2f} s  {rec}")
            else:
                out.append(f"{rel:9.2f} s  {rec['kind']}: {rec['text']}")
        return out

    def decisions(self) -> list[tuple]:
        """(t, health_state, decision, alarms, event) for every /apu/health record: what replay and live must agree on."""
        return [(round(h["t"], 6), h["health_state"], h["decision"], tuple(h["alarms"]),
                 None if not h.get("event") else (h["event"]["kind"], h["event"]["fault"], h["event"]["spn"],
                                                  h["event"]["fmi"], h["event"]["occurrence_count"]))
                for h in self.health]
