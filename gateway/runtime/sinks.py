"""Sinks the shell hands to the pipeline: tee to several, and a recorder of the diagnosis timeline."""

from __future__ import annotations


class TeeSink:
    """Pass every call to each of several sinks (e.g. the MCAP log and a timeline recorder)."""

    def __init__(self, *sinks):
        self.sinks = [s for s in sinks if s is not None]

    def frame(self, msg, direction="rx", ts_source="bus"):
        for s in self.sinks:
            s.frame(msg, direction, ts_source)

    def add_channel(self, topic, schema):
        for s in self.sinks:
            s.add_channel(topic, schema)

    def json(self, topic, t, obj):
        for s in self.sinks:
            s.json(topic, t, obj)


class NullSink:
    """Keeps nothing (a run without a log file)."""

    def frame(self, msg, direction="rx", ts_source="bus"):
        pass

    def add_channel(self, topic, schema):
        pass

    def json(self, topic, t, obj):
        pass


class TimelineSink:
    """Keeps the diagnosis timeline: fault-code events from /apu/health and gateway events."""

    def __init__(self):
        self.health: list[dict] = []
        self.events: list[dict] = []
        self.last_posterior: dict | None = None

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
            self.last_posterior = obj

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
