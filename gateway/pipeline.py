"""The one pipeline: frames in, diagnosis, frames out, everything to the log.

    bus --rx--> log raw --> decode --> E2E checks --> assemble --> EKF + classifier --> encode --tx--> bus
                                                                                  \\--> log every stage

The same object runs live (gateway.runtime.live), over a recorded file
(gateway.runtime.replay), in the demo and in the evaluation: there is no second,
simplified path. It does no I/O of its own: frames come in through `on_frame`,
time passes through `tick` (live only, so a silent ECU is noticed), frames to
send come back as a list, and records go to the `sink` it was given (an
McapLog, or a CollectingSink in tests and the evaluation). The clock is frame
time: every decision is a function of the frames and their timestamps, which is
why a replay of a log makes the decisions the live run made.

Nothing is lost: a frame is handed to the sink before anything can fail on it;
a frame that cannot be used (unknown id, wrong DLC, failed CRC, remote, error,
FD where classic is expected, from another node on the gateway's own ids) is
counted by kind in /gateway/stats and kept in /can/frames.

The sink is a gateway.sink.Sink (declared as python-can declares can.Listener): `frame`,
`add_channel`, `json`, `wants` (False: the per-step records of that topic are not built at all)
and, optionally, `json_text` (the per-step records arrive as ready JSON text).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import can

from gateway.assembly import Assembler
from gateway.codec.decode import FastDecoder
from gateway.codec.e2e import CounterMonitor
from gateway.codec.encode import GatewayEncoder
from gateway.contract import AUX_NAMES, ECU_MESSAGES, HYPOTHESES, INPUT_NAMES, MEASURED_NAMES, MODES
from gateway.diagnosis import Diagnoser
from gateway.estimation.model import STATE_NAMES
from gateway.faults import FaultCatalogue
from gateway.faults import dm1 as dm1_codec
from gateway.maintenance import MaintenanceNode
from gateway.recording import schemas
from gateway.recording.jsontext import RecordText
from gateway.sink import STEP_TOPICS, CollectingSink, Sink, sink_wants
from gateway.trend.monitor import TrendMonitor


EVENTS_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "apugw.GatewayEvent",
    "description": "Gateway events that are not diagnoses: ECU comm lost/back, id clashes, bus gaps, log errors.",
    "type": "object",
    "properties": {"t": {"type": "number", "description": "s"},
                   "kind": {"type": "string"},
                   "text": {"type": "string"}},
    "required": ["t", "kind", "text"],
}


@dataclass
class Stats:
    frames_rx: int = 0
    frames_tx: int = 0
    tx_errors: int = 0
    unknown_ids: int = 0
    clashes: int = 0
    dropped: int = 0          # frames the bus/kernel reports lost before we saw them
    log_errors: int = 0
    vectors: int = 0
    decoded: int = 0          # frames whose values reached the assembler
    errors: Counter = field(default_factory=Counter)
    per_message: Counter = field(default_factory=Counter)

    def error_total(self) -> int:
        return sum(self.errors.values())


def _num(v) -> float | None:
    if v is None:
        return None
    f = float(v)
    return None if math.isnan(f) or math.isinf(f) else f


_NEG_INF = -math.inf

__all__ = ["STEP_TOPICS", "CollectingSink", "Pipeline", "Sink", "Stats", "sink_wants"]



def _named(names, values) -> dict:
    """{name: value} with NaN and infinities as None (JSON has neither)."""
    return {n: (v if v == v and v not in (math.inf, -math.inf) else None) for n, v in zip(names, values.tolist())}


class Pipeline:
    def __init__(self, db, config: dict, sink: Sink, *, listen_only: bool = False, ts_source: str = "bus",
                 trend: bool = True, unit_history=None, history=None, unit: str | None = None):
        """listen_only: transmit nothing (and encode nothing: the frames would go nowhere).
        unit_history: the unit's healthy cycles (gateway.diagnosis.reference.UnitHistory), None for a new unit.
        trend: run the TrendMonitor (/apu/trend, /apu/forecast); off where nothing reads them
        (the evaluation scores the diagnosis of single cycles).
        history: the unit's FaultHistory (gateway.maintenance.history) or None; unit: its serial number."""
        self.db = db
        self.config = config
        self._text = RecordText(STATE_NAMES, MEASURED_NAMES, INPUT_NAMES, HYPOTHESES, AUX_NAMES, MODES)
        self.sink = sink
        self.listen_only = listen_only
        self.ts_source = ts_source
        a, c, tx, lg = config["assembly"], config["comm"], config["transmit"], config["log"]
        self.decoder = FastDecoder(db)
        self.counters = CounterMonitor()
        self.assembler = Assembler(db, a["step_s"], a["stale_factor"], a["max_gap_s"])
        self.diagnoser = Diagnoser(config, unit_history)
        self.catalogue = FaultCatalogue.default()
        self.encoder = GatewayEncoder(db)
        self.own_ids = self.encoder.own_ids
        self.ecu_names = set(ECU_MESSAGES)
        self._ecu_list = tuple(ECU_MESSAGES)
        self.ecu_ids = {(db.get_message_by_name(n).frame_id, False) for n in ECU_MESSAGES}
        self.silence_timeout = c["silence_timeout_s"]
        self.max_gap_s = a["max_gap_s"]
        self._epoch_candidate: float | None = None
        self.stuck_limit = int(c["stuck_counter_frames"])
        self.periods = {"health": tx["health_period_s"], "probs": tx["probabilities_period_s"],
                        "est": tx["estimates_period_s"], "heartbeat": tx["heartbeat_period_s"],
                        "dm1": tx["dm1_period_s"], "stats": lg["stats_period_s"]}
        self.estimator_every_n = int(lg["estimator_every_n"])
        self.next_due = {k: None for k in self.periods}
        self.stats = Stats()
        self.last_good: dict[str, float] = {}
        self.comm_ok = False          # no ECU seen yet
        self.now = -math.inf
        self._frame_t = -math.inf     # the latest frame time (self.now also moves with live ticks)
        self.last_step = None          # latest DiagnosisStep
        self.health_state = "COMM_FAULT"
        self.dm1_codes: tuple = ()
        self._stats_prev_t = None
        self._stats_prev_counts: Counter = Counter()
        # callables (vector, step) run after each diagnosis step: the evaluation's baselines see
        # exactly the vectors the method sees
        self.observers: list = []
        self.log = None                # the shell's McapLog, if any: its health shows in stats and heartbeat
        # name -> callable() -> dict of the shell's own counters, added to each /gateway/stats record
        # (the Foxglove live view's serving counts under "foxglove")
        self.stats_sources: dict = {}
        self.diagnoser.set_comm_ok(False, -math.inf)  # no ECU seen yet: COMM_FAULT until it is complete
        self._comm_next = -math.inf    # comm supervision runs every 10 ms of frame time, not per frame
        self._comm_checked_t = None    # the frame time it last ran at (_update_comm)
        self._wake = -math.inf         # earliest time any periodic work falls due
        self._due_min = -math.inf      # earliest deadline of the periodic frames and stats
        self._register_channels()
        # trend records (/apu/trend) and in-run forecasts (/apu/forecast) ride on every step
        self.trend = TrendMonitor(config, sink) if trend else None
        if self.trend is not None:
            self.observers.append(self.trend.on_step)
        # the J1939 maintenance node: DM2/DM4, requests, clears, the cycle summary, the fault history
        self.maintenance = MaintenanceNode(config, self.catalogue, self.diagnoser.alarms,
                                           lambda topic, t, obj: self._sink.json(topic, t, obj), self.event,
                                           history=history, unit=unit, listen_only=listen_only)
        for topic, schema in self.maintenance.channels().items():
            self._sink.add_channel(topic, schema)
        self.observers.append(self.maintenance.on_step)

    # -- setup --------------------------------------------------------------------------------
    @property
    def sink(self):
        return self._sink

    @sink.setter
    def sink(self, sink) -> None:
        """Also settles, once per sink, which per-step records are built and in which form."""
        self._sink = sink
        want = {topic: sink_wants(sink, topic) for topic in STEP_TOPICS}
        self._want_measurement = want["/apu/measurement"]
        self._want_estimator = (want["/apu/estimate"], want["/apu/innovation"], want["/apu/posterior"])
        self._want_any_estimator = any(self._want_estimator)
        self._json_text = getattr(sink, "json_text", None)

    def _register_channels(self) -> None:
        s = self.sink
        s.add_channel("/apu/measurement", schemas.measurement(self.db))
        s.add_channel("/apu/estimate", schemas.estimate(list(STATE_NAMES)))
        s.add_channel("/apu/innovation", schemas.innovation(list(MEASURED_NAMES)))
        s.add_channel("/apu/posterior", schemas.posterior(list(HYPOTHESES)))
        s.add_channel("/apu/health", schemas.health())
        s.add_channel("/gateway/stats", schemas.stats())
        s.add_channel("/gateway/events", EVENTS_SCHEMA)

    @property
    def log_state(self) -> str:
        """GW_Heartbeat.LogState, derived from the shell's log: OFF (none), ERROR (failed), OK."""
        if self.log is None:
            return "OFF"
        return "ERROR" if getattr(self.log, "failed", False) else "OK"

    # -- the shell calls these ----------------------------------------------------------------
    def on_frame(self, msg: can.Message) -> list[can.Message]:
        """One received frame. Returns the frames to transmit (empty when listen-only)."""
        self._sink.frame(msg, "rx", self.ts_source)   # first: nothing that follows can lose it
        st = self.stats
        st.frames_rx += 1
        t = msg.timestamp
        now = self.now
        time_ok = True
        if t - t != 0.0:  # NaN or infinite: kept in the log and checked, but unusable for anything timed
            st.errors["timestamp_invalid"] += 1
            time_ok = False
            t = now
        elif abs(t - now) > self.max_gap_s and now != _NEG_INF:   # (the test that fails per frame first)
            # A jump of the time base. One frame stamped far off (a corrupted timestamp) must not move
            # the clock for good (its checks still run, its values are not used); a new time base
            # (the ECU restarted, logs concatenated) is believed when the next frame confirms it.
            cand = self._epoch_candidate
            if cand is None or abs(t - cand) > self.max_gap_s:
                self._epoch_candidate = t
                st.errors["timestamp_backwards" if t < now else "timestamp_jump"] += 1
                time_ok = False
            else:
                self._new_time_base(t)
                now = self.now
        if time_ok:
            self._epoch_candidate = None
            # backwards from the frames before it: live, `now` may be a tick's host clock, ahead of
            # frames stamped earlier that were still queued in the socket
            if t < self._frame_t - 1e-3:
                st.errors["timestamp_backwards"] += 1
            else:
                if t > self._frame_t:
                    self._frame_t = t
                if t > now:
                    self.now = now = t
        if msg.is_error_frame:
            st.errors["error_frame"] += 1
            return self._schedule(now)
        if msg.is_remote_frame:
            st.errors["remote_frame"] += 1
            return self._schedule(now)
        if msg.is_extended_id and self.maintenance.wants(msg.arbitration_id):
            return self._maintenance_out(t, self.maintenance.on_frame(t, msg.arbitration_id, bytes(msg.data))) \
                + self._schedule(self.now)
        key = (msg.arbitration_id, msg.is_extended_id)   # one tuple for both lookups
        if key in self.own_ids:
            st.clashes += 1
            self.event(t, "id_clash", f"frame 0x{msg.arbitration_id:X} on one of the gateway's own ids "
                                       "from another node (spoofing or id clash); ignored")
            return self._schedule(now)
        fields = self.decoder.decode_fields(key, msg.data)
        if fields is None:
            st.unknown_ids += 1
            st.errors["unknown_id"] += 1
            return self._schedule(now)
        name, values, invalid, problem, counter = fields
        st.per_message[name] += 1
        ecu = name in self.ecu_names
        if ecu and msg.is_fd:
            st.errors["fd_unexpected"] += 1
            return self._schedule(now)
        if problem is not None:
            st.errors[problem] += 1
            return self._schedule(now)
        if counter is not None:
            kind = self.counters.check(name, counter)
            if kind is not None:
                st.errors[kind] += 1
                if kind == "counter_repeat":
                    # a repeated frame carries no new sample; a stuck counter is a frozen ECU
                    return self._schedule(now)
        if invalid:
            for kind in invalid.values():
                st.errors[kind] += 1
        if not time_ok:
            return self._schedule(now)
        st.decoded += 1
        if ecu:
            self.last_good[name] = t
        vector = self.assembler.add_values(name, t, values)
        if vector is not None:
            out = self._step(vector)
            out.extend(self._schedule(self.now))
            return out
        # the common end (no step): _schedule's first test inlined, as most frames have nothing due
        return self._schedule(now) if now >= self._wake else []

    def _new_time_base(self, t: float) -> None:
        """Frame time jumped and the jump was confirmed: restart everything that is timed by it."""
        self.event(t, "time_base", f"frame time jumped from {self.now:.3f} s to {t:.3f} s; timing restarted")
        self.now = self._frame_t = t
        self.assembler.restart_clock()
        self.last_good.clear()
        self.next_due = {k: None for k in self.periods}
        self._comm_next = -math.inf
        self._comm_checked_t = None
        self._wake = -math.inf
        self._due_min = -math.inf
        self._stats_prev_t = None

    def tick(self, now: float) -> list[can.Message]:
        """Time passes with no frame (live): notices a silent ECU and keeps the periodic frames going."""
        if now > self.now:
            self.now = now
        return self._maintenance_out(self.now, self.maintenance.poll(self.now)) + self._schedule(self.now)

    def _maintenance_out(self, t: float, frames: list[tuple[int, bytes]]) -> list[can.Message]:
        """The maintenance node's frames to send; DM1 again at once when it reset the alarm latch."""
        out = self._emit(lambda: [can.Message(timestamp=t, arbitration_id=i, is_extended_id=True, data=d, is_rx=False)
                                  for i, d in frames]) if frames else []
        if self.maintenance.alarms_reset:
            self.maintenance.alarms_reset = False
            self.dm1_codes = ()
            out.extend(self._send_dm1(t))
        return out

    # -- stages ---------------------------------------------------------------------------------
    def _update_comm(self, t: float) -> None:
        """ECU comm is ok when every ECU message had a good frame within the silence timeout and
        no rolling counter is stuck (runs at every step and every 10 ms of frame time)."""
        self._comm_checked_t = t
        ok = True
        last_good = self.last_good
        timeout = self.silence_timeout
        repeats, limit = self.counters.repeats, self.stuck_limit     # CounterMonitor.stuck, inlined
        for n in self._ecu_list:
            g = last_good.get(n)
            if g is None or not t - g <= timeout or repeats.get(n, 0) >= limit:
                ok = False
                break
        if ok != self.comm_ok:
            self.comm_ok = ok
            self.diagnoser.set_comm_ok(ok, t)
            self.event(t, "comm_ok" if ok else "comm_fault",
                        "ECU traffic complete and fresh" if ok else self._comm_reason(t))

    def _comm_reason(self, t: float) -> str:
        silent = [n for n in sorted(self.ecu_names) if t - self.last_good.get(n, -math.inf) > self.silence_timeout]
        stuck = [n for n in sorted(self.ecu_names) if self.counters.stuck(n, self.stuck_limit)]
        parts = []
        if silent:
            parts.append("no good frame for > %.2f s: %s" % (self.silence_timeout, ", ".join(silent)))
        if stuck:
            parts.append("rolling counter stuck: " + ", ".join(stuck))
        return "; ".join(parts) or "ECU traffic incomplete"

    def event(self, t: float, kind: str, text: str) -> None:
        self._sink.json("/gateway/events", t, {"t": t, "kind": kind, "text": text})

    def _step(self, m) -> list[can.Message]:
        st = self.stats
        st.vectors += 1
        self._update_comm(m.t)
        if self._want_measurement:
            self._log_measurement(m)
        step = self.diagnoser.step(m)
        self.last_step = step
        for observe in self.observers:
            observe(m, step)
        if self._want_any_estimator and st.vectors % self.estimator_every_n == 0:
            self._log_estimator(step)
        out: list[can.Message] = []
        changed = step.health_state != self.health_state
        self.health_state = step.health_state
        for ev in step.events:
            self._sink.json("/apu/health", step.t, self._health_record(step, ev))
        if changed and not step.events:
            self._sink.json("/apu/health", step.t, self._health_record(step, None))
        if changed:
            out.extend(self._send_health(step.t))
        codes = tuple(step.alarms)
        if codes != self.dm1_codes:
            self.dm1_codes = codes
            out.extend(self._send_dm1(step.t))
        if self.maintenance.sessions or self.maintenance.alarms_reset:
            out.extend(self._maintenance_out(step.t, self.maintenance.poll(step.t)))
        return out

    def _measurement_record(self, m) -> dict:
        return m.as_dict()

    def _log_measurement(self, m) -> None:
        text = self._json_text
        t = m.t
        if text is not None and type(t) is float and tuple(m.aux) == AUX_NAMES:
            y, valid, u, u_valid = m.lists()
            text("/apu/measurement", t, self._text.measurement(t, y, valid, u, u_valid, u_valid[0], m.aux))
        else:
            self._sink.json("/apu/measurement", t, self._measurement_record(m))

    def _log_estimator(self, step) -> None:
        text = self._json_text
        if text is not None and type(step.t) is float and step.state_names == STATE_NAMES \
                and len(step.posterior) == len(HYPOTHESES):
            self._log_estimator_text(step, text)
            return
        want_est, want_innov, want_post = self._want_estimator
        t = step.t
        names = step.state_names
        if want_est:
            self._log_estimate_dict(step, t, names)
        if want_innov:
            self._log_innovation_dict(step, t)
        if want_post:
            self._log_posterior_dict(step, t)

    def _log_estimator_text(self, step, text) -> None:
        want_est, want_innov, want_post = self._want_estimator
        t = step.t
        rt = self._text
        if want_est:
            text("/apu/estimate", t, rt.estimate(t, step.state.tolist(), step.std.tolist()))
        if want_innov:
            nis = step.nis
            _, innovation, normalized, gated, _ = step.lists()    # the values, without making the arrays
            text("/apu/innovation", t, rt.innovation(
                t, innovation, normalized, None if nis is None else float(nis), int(step.dof), gated))
        if want_post:
            text("/apu/posterior", t, rt.posterior(t, step.posterior_list, step.map_hypothesis,
                                                   float(step.map_probability)))

    def _log_estimate_dict(self, step, t, names) -> None:
        self._sink.json("/apu/estimate", t, {
            "t": t,
            "state": _named(names, step.state),
            "std": _named(names, step.std),
        })

    def _log_innovation_dict(self, step, t) -> None:
        self._sink.json("/apu/innovation", t, {
            "t": t,
            "innovation": _named(MEASURED_NAMES, step.innovation),
            "normalized": _named(MEASURED_NAMES, step.normalized),
            "nis": _num(step.nis), "dof": int(step.dof),
            "gated": [n for i, n in enumerate(MEASURED_NAMES) if step.gated[i]],
        })

    def _log_posterior_dict(self, step, t) -> None:
        self._sink.json("/apu/posterior", t, {
            "t": t,
            "posterior": dict(zip(HYPOTHESES, step.posterior.tolist())),
            "map": step.map_hypothesis, "map_probability": float(step.map_probability),
        })

    def _health_record(self, step, ev) -> dict:
        rec = {"t": step.t, "health_state": step.health_state, "decision": step.decision,
               "alarms": list(step.alarms), "event": None}
        if ev is not None:
            rec["event"] = {"kind": ev.kind, "fault": ev.fault, "spn": int(ev.spn), "fmi": int(ev.fmi),
                            "occurrence_count": int(ev.occurrence_count)}
        return rec

    # -- transmission -------------------------------------------------------------------------
    def _due(self, key: str, t: float) -> bool:
        nd = self.next_due[key]
        if nd is None or t >= nd:
            period = self.periods[key]
            self.next_due[key] = (t + period) if nd is None or t - nd > period else nd + period
            return True
        return False

    def _emit(self, build) -> list[can.Message]:
        """build() -> the frames to send, called only when the gateway transmits (listen-only builds
        nothing: the frames would go nowhere); they are logged as tx and counted."""
        if self.listen_only:
            return []
        frames = build()
        for f in frames:
            self._sink.frame(f, "tx", "host")
        self.stats.frames_tx += len(frames)
        return frames

    def _send_health(self, t: float) -> list[can.Message]:
        self.next_due["health"] = t + self.periods["health"]
        return self._emit(lambda: [self._health_frame(t)])

    def _health_frame(self, t: float) -> can.Message:
        step = self.last_step
        if step is None:
            return self.encoder.health_status(t, self.health_state, "healthy", 0.0, 0, False, self.comm_ok)
        return self.encoder.health_status(t, self.health_state, step.map_hypothesis, step.map_probability,
                                          len(step.alarms), bool(step.alarms), self.comm_ok)

    def _send_dm1(self, t: float) -> list[can.Message]:
        """DM1 with the latched codes: one frame for up to one DTC, J1939-21 BAM for more."""
        self.next_due["dm1"] = t + self.periods["dm1"]
        return self._emit(lambda: self._dm1_frames(t))

    def _dm1_frames(self, t: float) -> list[can.Message]:
        occurrences = self.diagnoser.alarms.occurrences
        dtcs, lamps = [], set()
        for fault in self.dm1_codes:
            e = self.catalogue[fault]
            if e.spn is None:
                continue
            dtcs.append(dm1_codec.Dtc(e.spn, e.fmi, occurrences.get(fault, 1)))
            if e.lamp:
                lamps.add(e.lamp)
        return [can.Message(timestamp=t, arbitration_id=fid, is_extended_id=True, data=data, is_rx=False)
                for fid, data in dm1_codec.dm1_frames(dtcs, lamps)]

    def _heartbeat(self, t: float) -> can.Message:
        state = "NO_ECU" if not self.comm_ok else ("DEGRADED" if self.log_state == "ERROR" else "RUNNING")
        return self.encoder.heartbeat(t, state, self.log_state, self.stats.frames_rx, self.stats.error_total(),
                                      self.stats.clashes)

    def _schedule(self, t: float) -> list[can.Message]:
        """Periodic work due at frame time t."""
        if t < self._wake:  # nothing falls due before the earliest deadline: the common case, per frame
            return []
        if t == _NEG_INF:
            return []
        if t >= self._comm_next:
            self._comm_next = t + 0.01
            # After a vector, _step has just run the supervision at this same frame time and nothing
            # since changed what it reads (last_good, the counters): it would find the same again.
            if t != self._comm_checked_t:
                self._update_comm(t)
        if not self.comm_ok and self.health_state != "COMM_FAULT" and self.last_step is not None:
            # no vector comes while the ECU is silent: the health state must still change
            self.health_state = "COMM_FAULT"
            self._sink.json("/apu/health", t, {"t": t, "health_state": "COMM_FAULT", "decision": "unavailable",
                                              "alarms": list(self.dm1_codes), "event": None})
            out = self._send_health(t)
        else:
            out = []
        if t >= self._due_min:  # (a lower bound: deadlines only move later between the checks)
            if self._due("health", t):
                out.extend(self._send_health(t))
            step = self.last_step
            if self._due("probs", t) and step is not None:
                out.extend(self._emit(lambda: self.encoder.fault_probabilities(t, step.posterior)))
            if self._due("est", t) and step is not None:
                out.extend(self._emit(lambda: self.encoder.estimates(
                    t, dict(zip(step.state_names, step.state.tolist())))))
            if self._due("heartbeat", t):
                out.extend(self._emit(lambda: [self._heartbeat(t)]))
            if self._due("dm1", t):
                out.extend(self._send_dm1(t))
            if self._due("stats", t):
                self._log_stats(t)
            due = self.next_due.values()
            self._due_min = _NEG_INF if None in due else min(due)
        self._wake = min(self._comm_next, self._due_min)
        return out

    def _log_stats(self, t: float) -> None:
        st = self.stats
        rates = {}
        if self._stats_prev_t is not None and t > self._stats_prev_t:
            dt = t - self._stats_prev_t
            for name, n in st.per_message.items():
                rates[name] = (n - self._stats_prev_counts.get(name, 0)) / dt
        self._stats_prev_t = t
        self._stats_prev_counts = Counter(st.per_message)
        self._sink.json("/gateway/stats", t, self.stats_record(t, rates))

    def stats_record(self, t: float, rates: dict | None = None) -> dict:
        st = self.stats
        if self.log is not None:
            st.log_errors = int(getattr(self.log, "log_errors", 0))
        rec = {"t": t, "frames_rx": st.frames_rx, "frames_tx": st.frames_tx, "rates_fps": rates or {},
               "errors": dict(st.errors), "unknown_ids": st.unknown_ids, "clashes": st.clashes,
               "dropped": st.dropped, "log_errors": st.log_errors, "vectors": st.vectors, "decoded": st.decoded,
               "tx_errors": st.tx_errors}
        for name, counts in self.stats_sources.items():
            rec[name] = counts()
        return rec

    def finish(self) -> None:
        """End of a replay or a run: the run's trend record and a final stats record."""
        if self.now != -math.inf:
            if self.trend is not None:
                self.trend.finish(self.now)
            self.maintenance.finish(self.now)
            self._sink.json("/gateway/stats", self.now, self.stats_record(self.now))
