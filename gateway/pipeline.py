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

import can

from gateway.assembly import Assembler
from gateway.codec.decode import FastDecoder
from gateway.codec.e2e import CounterMonitor
from gateway.codec.encode import GatewayEncoder
from gateway.contract import ECU_MESSAGES
from gateway.diagnosis import Diagnoser
from gateway.estimation.model import STATE_NAMES
from gateway.faults import FaultCatalogue
from gateway.maintenance import MaintenanceNode
from gateway.recording import schemas
from gateway.sink import STEP_TOPICS, CollectingSink, Sink, sink_wants
from gateway.stages import CommSupervisor, FrameClock, MessageRates, ShellState, Stats, StepRecorder, TransmitSchedule
from gateway.stages.dm1 import dm1_messages
from gateway.stages.intake import FrameIntake
from gateway.stages.steps import _named  # noqa: F401 (tests compare records with it)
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


_NEG_INF = -math.inf
_NO_SHELL = ShellState()   # a run without a shell of its own: no log, nothing dropped, no transmit errors

__all__ = ["STEP_TOPICS", "CollectingSink", "Pipeline", "Sink", "Stats", "sink_wants"]


class Pipeline:
    """Frames in, frames out, records to the sink: the stages (gateway.stages) composed.

    on_frame: log the frame, take its time (FrameClock), reject what cannot be used, decode and
    check it, keep the ECU's good frames for the supervision (CommSupervisor), assemble; a complete
    vector makes a diagnosis step (records by StepRecorder, the health and DM1 frames it changes);
    then whatever periodic work falls due (TransmitSchedule).
    """

    def __init__(self, db, config: dict, sink: Sink, *, listen_only: bool = False, ts_source: str = "bus",
                 trend: bool = True, unit_history=None, history=None, unit: str | None = None):
        """listen_only: transmit nothing (and encode nothing: the frames would go nowhere).
        unit_history: the unit's healthy cycles (gateway.diagnosis.reference.UnitHistory), None for a new unit.
        trend: run the TrendMonitor (/apu/trend, /apu/forecast); off where nothing reads them
        (the evaluation scores the diagnosis of single cycles).
        history: the unit's FaultHistory (gateway.maintenance.history) or None; unit: its serial number."""
        self.db = db
        self.config = config
        a, c, tx, lg = config["assembly"], config["comm"], config["transmit"], config["log"]
        self.estimator_every_n = int(lg["estimator_every_n"])
        self.recorder = StepRecorder(sink, self.estimator_every_n)
        self._sink = sink
        self.listen_only = listen_only
        self.ts_source = ts_source
        self.decoder = FastDecoder(db)
        self.counters = CounterMonitor()
        self.assembler = Assembler(db, a["step_s"], a["stale_factor"], a["max_gap_s"])
        self.diagnoser = Diagnoser(config, unit_history)
        self.catalogue = FaultCatalogue.default()
        self.encoder = GatewayEncoder(db)
        self.own_ids = self.encoder.own_ids
        self.clock = FrameClock(a["max_gap_s"])
        self.comm = CommSupervisor(ECU_MESSAGES, self.counters, c["silence_timeout_s"], int(c["stuck_counter_frames"]))
        self.schedule = TransmitSchedule({
            "health": tx["health_period_s"], "probs": tx["probabilities_period_s"], "est": tx["estimates_period_s"],
            "heartbeat": tx["heartbeat_period_s"], "dm1": tx["dm1_period_s"], "stats": lg["stats_period_s"]})
        self.stats = Stats()
        self.intake = FrameIntake(self.decoder, self.counters, self.assembler, self.comm, self.stats, ECU_MESSAGES)
        self.last_step = None          # latest DiagnosisStep
        self.health_state = "COMM_FAULT"
        self.dm1_codes: tuple = ()
        self.rates = MessageRates()
        # callables (vector, step) run after each diagnosis step: the evaluation's baselines see
        # exactly the vectors the method sees
        self.observers: list = []
        # name -> callable() -> dict of the shell's own counters, added to each /gateway/stats record
        # (the Foxglove live view's serving counts under "foxglove")
        self.stats_sources: dict = {}
        self.diagnoser.set_comm_ok(False, -math.inf)  # no ECU seen yet: COMM_FAULT until it is complete
        self._wake = -math.inf         # earliest time any periodic work falls due
        self._register_channels()
        # trend records (/apu/trend) and in-run forecasts (/apu/forecast) ride on every step
        self.trend = TrendMonitor(config, sink) if trend else None
        if self.trend is not None:
            self.observers.append(self.trend.on_step)
        # the J1939 maintenance node: DM2/DM4, requests, clears, the cycle summary, the fault history
        self.maintenance = MaintenanceNode(config, self.catalogue, self.diagnoser.alarms,
                                           lambda topic, t, obj: self.sink.json(topic, t, obj), self.event,
                                           history=history, unit=unit, listen_only=listen_only)
        for topic, schema in self.maintenance.channels().items():
            self.sink.add_channel(topic, schema)
        self.observers.append(self.maintenance.on_step)

    # -- setup --------------------------------------------------------------------------------
    @property
    def sink(self):
        return self._sink

    @sink.setter
    def sink(self, sink) -> None:
        """Also settles, once per sink, which per-step records are built and in which form."""
        self._sink = self.recorder.sink = sink

    @property
    def now(self) -> float:
        return self.clock.now

    @property
    def comm_ok(self) -> bool:
        return self.comm.ok

    def _register_channels(self) -> None:
        for topic, schema in schemas.standard(STATE_NAMES, self.db).items():
            self.sink.add_channel(topic, schema)
        self.sink.add_channel("/gateway/events", EVENTS_SCHEMA)

    # -- the shell calls these ----------------------------------------------------------------
    def on_frame(self, msg: can.Message, shell: ShellState = _NO_SHELL) -> list[can.Message]:
        """One received frame. Returns the frames to transmit (empty when listen-only).
        shell: the shell's own health, reported in the heartbeat and stats that fall due."""
        self._sink.frame(msg, "rx", self.ts_source)   # first: nothing that follows can lose it
        st = self.stats
        st.frames_rx += 1
        t, time_ok, problem = self.clock.accept(msg.timestamp)
        if problem == "time_base":
            self._new_time_base(t)
        elif problem is not None:
            st.errors[problem] += 1
        if msg.is_error_frame or msg.is_remote_frame:
            st.errors["error_frame" if msg.is_error_frame else "remote_frame"] += 1
            return self._schedule(self.clock.now, shell)
        if msg.is_extended_id and self.maintenance.wants(msg.arbitration_id):
            return self._maintenance_out(t, self.maintenance.on_frame(t, msg.arbitration_id, bytes(msg.data))) \
                + self._schedule(self.clock.now, shell)
        key = (msg.arbitration_id, msg.is_extended_id)
        if key in self.own_ids:
            st.clashes += 1
            self.event(t, "id_clash", f"frame 0x{msg.arbitration_id:X} on one of the gateway's own ids "
                                       "from another node (spoofing or id clash); ignored")
            return self._schedule(self.clock.now, shell)
        vector = self.intake.vector(key, msg, t, time_ok)
        if vector is None:
            return self._schedule(self.clock.now, shell)
        out = self._step(vector)
        out.extend(self._schedule(self.clock.now, shell))
        return out

    def _new_time_base(self, t: float) -> None:
        """Frame time jumped and the jump was confirmed: restart everything that is timed by it."""
        self.event(t, "time_base", f"frame time jumped from {self.clock.rebased_from:.3f} s to {t:.3f} s; "
                                   "timing restarted")
        self.assembler.restart_clock()
        self.comm.restart()
        self.schedule.restart()
        self._wake = -math.inf
        self.rates.restart()

    def tick(self, now: float, shell: ShellState = _NO_SHELL) -> list[can.Message]:
        """Time passes with no frame (live): notices a silent ECU and keeps the periodic frames going."""
        now = self.clock.advance(now)
        return self._maintenance_out(now, self.maintenance.poll(now)) + self._schedule(now, shell)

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
        """The supervision's verdict at t; a change goes to the diagnoser and the events."""
        ok = self.comm.check(t)
        if ok is not None:
            self.diagnoser.set_comm_ok(ok, t)
            self.event(t, "comm_ok" if ok else "comm_fault",
                        "ECU traffic complete and fresh" if ok else self.comm.reason(t))

    def event(self, t: float, kind: str, text: str) -> None:
        self.sink.json("/gateway/events", t, {"t": t, "kind": kind, "text": text})

    def _step(self, m) -> list[can.Message]:
        st = self.stats
        st.vectors += 1
        self._update_comm(m.t)
        self.recorder.measurement(m)
        step = self.diagnoser.step(m)
        self.last_step = step
        for observe in self.observers:
            observe(m, step)
        self.recorder.estimator(step, st.vectors)
        out: list[can.Message] = []
        changed = step.health_state != self.health_state
        self.health_state = step.health_state
        self.recorder.health(step, changed)
        if changed:
            out.extend(self._send_health(step.t))
        codes = tuple(step.alarms)
        if codes != self.dm1_codes:
            self.dm1_codes = codes
            out.extend(self._send_dm1(step.t))
        if self.maintenance.sessions or self.maintenance.alarms_reset:
            out.extend(self._maintenance_out(step.t, self.maintenance.poll(step.t)))
        return out

    # -- transmission -------------------------------------------------------------------------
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
        self.schedule.sent("health", t)
        return self._emit(lambda: [self._health_frame(t)])

    def _health_frame(self, t: float) -> can.Message:
        step = self.last_step
        if step is None:
            return self.encoder.health_status(t, self.health_state, "healthy", 0.0, 0, False, self.comm.ok)
        return self.encoder.health_status(t, self.health_state, step.map_hypothesis, step.map_probability,
                                          len(step.alarms), bool(step.alarms), self.comm.ok)

    def _send_dm1(self, t: float) -> list[can.Message]:
        """DM1 with the latched codes: one frame for up to one DTC, J1939-21 BAM for more."""
        self.schedule.sent("dm1", t)
        return self._emit(lambda: dm1_messages(self.catalogue, self.dm1_codes, self.diagnoser.alarms.occurrences, t))

    def _heartbeat(self, t: float, shell: ShellState) -> can.Message:
        log_state = shell.log_state
        state = "NO_ECU" if not self.comm.ok else ("DEGRADED" if log_state == "ERROR" else "RUNNING")
        return self.encoder.heartbeat(t, state, log_state, self.stats.frames_rx, self.stats.error_total(),
                                      self.stats.clashes)

    def _schedule(self, t: float, shell: ShellState) -> list[can.Message]:
        """Periodic work due at frame time t: the comm supervision, and the periodic frames and stats."""
        if t < self._wake or t == _NEG_INF:  # nothing falls due before the earliest deadline
            return []
        comm = self.comm
        # after a vector, _step has just run the supervision at this same frame time and nothing since
        # changed what it reads (last good frames, the counters): it would find the same again
        if comm.due(t) and t != comm.checked_t:
            self._update_comm(t)
        out = []
        if not comm.ok and self.health_state != "COMM_FAULT" and self.last_step is not None:
            # no vector comes while the ECU is silent: the health state must still change
            self.health_state = "COMM_FAULT"
            self.recorder.comm_fault(t, self.dm1_codes)
            out = self._send_health(t)
        if t >= self.schedule.earliest:  # (a lower bound: deadlines only move later between the checks)
            out.extend(self._periodic(t, shell))
        self._wake = min(comm.next_check, self.schedule.earliest)
        return out

    def _periodic(self, t: float, shell: ShellState) -> list[can.Message]:
        """The periodic frames and the stats record that are due at t."""
        due, step, out = self.schedule.due, self.last_step, []
        if due("health", t):
            out.extend(self._send_health(t))
        if due("probs", t) and step is not None:
            out.extend(self._emit(lambda: self.encoder.fault_probabilities(t, step.posterior)))
        if due("est", t) and step is not None:
            out.extend(self._emit(lambda: self.encoder.estimates(t, dict(zip(step.state_names, step.state.tolist())))))
        if due("heartbeat", t):
            out.extend(self._emit(lambda: [self._heartbeat(t, shell)]))
        if due("dm1", t):
            out.extend(self._send_dm1(t))
        if due("stats", t):
            self._log_stats(t, shell)
        self.schedule.settle()
        return out

    def _log_stats(self, t: float, shell: ShellState) -> None:
        self.sink.json("/gateway/stats", t,
                       self.stats_record(t, self.rates.since_last(t, self.stats.per_message), shell))

    def stats_record(self, t: float, rates: dict | None = None, shell: ShellState = _NO_SHELL) -> dict:
        """The counters at t, the shell's (its log errors, drops, transmit errors) and the shell's own
        counters (stats_sources) with them."""
        rec = self.stats.record(t, rates, shell)
        for name, counts in self.stats_sources.items():
            rec[name] = counts()
        return rec

    def finish(self, shell: ShellState = _NO_SHELL) -> None:
        """End of a replay or a run: the run's trend record and a final stats record."""
        now = self.clock.now
        if now != -math.inf:
            if self.trend is not None:
                self.trend.finish(now)
            self.maintenance.finish(now)
            self.sink.json("/gateway/stats", now, self.stats_record(now, None, shell))
