"""StepRecorder: the records of each diagnosis step, built for the sink only when it wants them."""

from __future__ import annotations

import math

from gateway.contract import AUX_NAMES, HYPOTHESES, INPUT_NAMES, MEASURED_NAMES, MODES
from gateway.estimation.model import STATE_NAMES
from gateway.recording.jsontext import RecordText
from gateway.sink import STEP_TOPICS, sink_wants


def _num(v) -> float | None:
    if v is None:
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _named(names, values) -> dict:
    """{name: value} with NaN and infinities as None (JSON has neither)."""
    return {n: (v if math.isfinite(v) else None) for n, v in zip(names, values.tolist())}


class StepRecorder:
    """/apu/measurement at every step, /apu/estimate, /apu/innovation and /apu/posterior at every
    `every_n`-th, /apu/health at each fault-code event and health change.

    Which per-step records are built, and in which form, is settled once per sink: none of a topic
    the sink does not want; ready JSON text (gateway.recording.jsontext, the same record) for a
    sink with `json_text`, dicts for any other.
    """

    def __init__(self, sink, every_n: int) -> None:
        self.every_n = every_n
        self._text = RecordText(STATE_NAMES, MEASURED_NAMES, INPUT_NAMES, HYPOTHESES, AUX_NAMES, MODES)
        self.sink = sink

    @property
    def sink(self):
        return self._sink

    @sink.setter
    def sink(self, sink) -> None:
        self._sink = sink
        want = {topic: sink_wants(sink, topic) for topic in STEP_TOPICS}
        self._want_measurement = want["/apu/measurement"]
        self._want_estimator = (want["/apu/estimate"], want["/apu/innovation"], want["/apu/posterior"])
        self._want_any_estimator = any(self._want_estimator)
        self._json_text = getattr(sink, "json_text", None)

    # -- per step -------------------------------------------------------------------------------
    def measurement(self, m) -> None:
        if not self._want_measurement:
            return
        text = self._json_text
        t = m.t
        if text is not None and type(t) is float and tuple(m.aux) == AUX_NAMES:
            y, valid, u, u_valid = m.lists()
            text("/apu/measurement", t, self._text.measurement(t, y, valid, u, u_valid, u_valid[0], m.aux))
        else:
            self._sink.json("/apu/measurement", t, self._measurement_record(m))

    def _measurement_record(self, m) -> dict:
        return m.as_dict()

    def estimator(self, step, n_vectors: int) -> None:
        """The estimator's records of the n-th vector's step (every every_n-th)."""
        if not self._want_any_estimator or n_vectors % self.every_n:
            return
        text = self._json_text
        if text is not None and type(step.t) is float and step.state_names == STATE_NAMES \
                and len(step.posterior) == len(HYPOTHESES):
            self._estimator_text(step, text)
            return
        want_est, want_innov, want_post = self._want_estimator
        if want_est:
            self._sink.json("/apu/estimate", step.t, self.estimate_record(step))
        if want_innov:
            self._sink.json("/apu/innovation", step.t, self.innovation_record(step))
        if want_post:
            self._sink.json("/apu/posterior", step.t, self.posterior_record(step))

    def _estimator_text(self, step, text) -> None:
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

    @staticmethod
    def estimate_record(step) -> dict:
        return {"t": step.t, "state": _named(step.state_names, step.state), "std": _named(step.state_names, step.std)}

    @staticmethod
    def innovation_record(step) -> dict:
        return {"t": step.t,
                "innovation": _named(MEASURED_NAMES, step.innovation),
                "normalized": _named(MEASURED_NAMES, step.normalized),
                "nis": _num(step.nis), "dof": int(step.dof),
                "gated": [n for i, n in enumerate(MEASURED_NAMES) if step.gated[i]]}

    @staticmethod
    def posterior_record(step) -> dict:
        return {"t": step.t, "posterior": dict(zip(HYPOTHESES, step.posterior.tolist())),
                "map": step.map_hypothesis, "map_probability": float(step.map_probability)}

    # -- health -------------------------------------------------------------------------------
    def health(self, step, changed: bool) -> None:
        """/apu/health: one record per fault-code event of the step, or one for a change without any."""
        for ev in step.events:
            self._sink.json("/apu/health", step.t, self.health_record(step, ev))
        if changed and not step.events:
            self._sink.json("/apu/health", step.t, self.health_record(step, None))

    def comm_fault(self, t: float, alarms) -> None:
        """/apu/health when the ECU falls silent: no step comes, the state must still change."""
        self._sink.json("/apu/health", t, {"t": t, "health_state": "COMM_FAULT", "decision": "unavailable",
                                           "alarms": list(alarms), "event": None})

    @staticmethod
    def health_record(step, ev) -> dict:
        rec = {"t": step.t, "health_state": step.health_state, "decision": step.decision,
               "alarms": list(step.alarms), "event": None}
        if ev is not None:
            rec["event"] = {"kind": ev.kind, "fault": ev.fault, "spn": int(ev.spn), "fmi": int(ev.fmi),
                            "occurrence_count": int(ev.occurrence_count)}
        return rec
