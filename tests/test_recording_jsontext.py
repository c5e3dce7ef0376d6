"""The per-step records' JSON text (gateway.recording.jsontext) is exactly the dict path's text, and the
pipeline builds no per-step record that no sink wants."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.config import load_config
from gateway.contract import AUXILIARY, HYPOTHESES, INPUT_NAMES, MEASURED_NAMES, MODES, load_database
from gateway.estimation.model import STATE_NAMES
from gateway.pipeline import STEP_TOPICS, CollectingSink, Pipeline, _named
from gateway.recording.jsontext import HAVE_ORJSON, RecordText
from gateway.recording.writer import dumps
from gateway.runtime.sinks import NullSink, TeeSink, TimelineSink
from gateway.stages import StepRecorder
from sim.scenario import Scenario, run_scenario

DB = load_database()
CFG = load_config()
AUX = tuple(a[0] for a in AUXILIARY)
RT = RecordText(STATE_NAMES, MEASURED_NAMES, INPUT_NAMES, HYPOTHESES, AUX, MODES, fast=False)
# orjson's numbers (when installed): other spellings of exponents, the same floats
FAST = RecordText(STATE_NAMES, MEASURED_NAMES, INPUT_NAMES, HYPOTHESES, AUX, MODES, fast=True)
FRAMES = run_scenario(Scenario(duration_s=12.0, seed=5, fault="egt_overtemp")).frames

# every float the records can meet, the ones JSON has no text for included
floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 1e-7, 1e16, 5e-324]))


def _same_record(text: str, d: dict) -> None:
    """`text` reads back as the record dumps() writes for `d`: same keys in the same order, same floats."""
    got, want = json.loads(text), json.loads(dumps(d))
    assert got == want and list(got) == list(want)
    assert json.dumps(got) == json.dumps(want)  # nested key order and -0.0 vs 0.0 too


@settings(max_examples=300, deadline=None)
@given(st.lists(floats, min_size=2 * len(STATE_NAMES), max_size=2 * len(STATE_NAMES)), floats)
def test_estimate_text_is_the_dict_paths_text(values, t):
    n = len(STATE_NAMES)
    state, std = values[:n], values[n:]
    d = {"t": t, "state": _named(STATE_NAMES, np.array(state)), "std": _named(STATE_NAMES, np.array(std))}
    assert RT.estimate(t, state, std) == dumps(d).decode()
    _same_record(FAST.estimate(t, state, std), d)


@settings(max_examples=300, deadline=None)
@given(st.lists(floats, min_size=10, max_size=10), st.one_of(st.none(), floats), st.integers(0, 5),
       st.lists(st.booleans(), min_size=5, max_size=5), floats)
def test_innovation_text_is_the_dict_paths_text(values, nis, dof, gated, t):
    r, nr = values[:5], values[5:]
    d = {"t": t, "innovation": _named(MEASURED_NAMES, np.array(r)), "normalized": _named(MEASURED_NAMES, np.array(nr)),
         "nis": None if nis is None or not math.isfinite(nis) else nis, "dof": dof,
         "gated": [n for n, g in zip(MEASURED_NAMES, gated) if g]}
    assert RT.innovation(t, r, nr, nis, dof, gated) == dumps(d).decode()
    _same_record(FAST.innovation(t, r, nr, nis, dof, gated), d)


@settings(max_examples=300, deadline=None)
@given(st.lists(floats, min_size=len(HYPOTHESES), max_size=len(HYPOTHESES)), st.sampled_from(HYPOTHESES), floats,
       floats)
def test_posterior_text_is_the_dict_paths_text(post, map_h, map_p, t):
    d = {"t": t, "posterior": dict(zip(HYPOTHESES, post)), "map": map_h, "map_probability": map_p}
    assert RT.posterior(t, post, map_h, map_p) == dumps(d).decode()
    _same_record(FAST.posterior(t, post, map_h, map_p), d)


@settings(max_examples=300, deadline=None)
@given(st.lists(floats, min_size=5, max_size=5), st.lists(st.booleans(), min_size=5, max_size=5),
       st.lists(floats, min_size=8, max_size=8), st.lists(st.booleans(), min_size=8, max_size=8),
       st.integers(-2, 9), st.one_of(st.none(), floats), floats)
def test_measurement_text_is_the_dict_paths_text(y, valid, u, u_valid, mode, oil, t):
    u[0] = float(mode)  # the mode is an index (valid mode values are never NaN)
    aux = {AUX[0]: oil}
    d = {"t": t}
    for n, v, ok in zip(MEASURED_NAMES, y, valid):
        d[n] = v if ok else None
    for n, v, ok in zip(INPUT_NAMES, u, u_valid):
        d[n] = v if ok else None
    d["mode_name"] = MODES[mode] if u_valid[0] and 0 <= mode < len(MODES) else None
    d.update(aux)
    assert RT.measurement(t, y, valid, u, u_valid, u_valid[0], aux) == dumps(d).decode()
    _same_record(FAST.measurement(t, y, valid, u, u_valid, u_valid[0], aux), d)


class TextSink:
    """Takes the per-step records as text (as McapLog does) and everything else as dicts."""

    def __init__(self):
        self.text: dict[str, list[str]] = {}
        self.records: dict[str, list[dict]] = {}

    def frame(self, msg, direction="rx", ts_source="bus"):
        pass

    def add_channel(self, topic, schema):
        pass

    def json(self, topic, t, obj):
        self.records.setdefault(topic, []).append(obj)

    def json_text(self, topic, t, text):
        self.text.setdefault(topic, []).append(text)


def _run(sink) -> Pipeline:
    p = Pipeline(DB, CFG, sink, ts_source="recorded")
    for f in FRAMES:
        p.on_frame(f)
    p.finish()
    return p


@pytest.mark.parametrize("fast", [False, True] if HAVE_ORJSON else [False])
def test_text_records_of_a_run_are_the_dict_records_of_the_same_run(monkeypatch, fast):
    import gateway.stages.steps as steps_module
    monkeypatch.setattr(steps_module, "RecordText",
                        lambda *a: RecordText(*a, fast=fast))
    by_dict = CollectingSink(keep_frames=False)
    _run(by_dict)
    by_text = TextSink()
    _run(by_text)
    for topic in STEP_TOPICS:
        want = by_dict.records[topic]
        assert len(want) > 400
        if fast:
            assert [json.loads(x) for x in by_text.text[topic]] == [json.loads(dumps(d)) for d in want]
        else:
            assert by_text.text[topic] == [dumps(d).decode() for d in want]
        assert topic not in by_text.records
    # the rare topics still go as dicts, unchanged
    for topic in ("/apu/health", "/gateway/stats"):
        assert by_text.records[topic] == by_dict.records[topic]


def test_a_tee_with_a_dict_sink_hands_dicts_to_all_and_never_parses_text(monkeypatch):
    """A Tee of a text sink and a sink that wants per-step dicts: the pipeline builds the dicts
    once and both get them (the text sink through `json`); no record is made as text and parsed
    back. A Tee of text sinks, or with dict sinks that want no per-step topic, takes text."""
    import gateway.runtime.sinks as sinks_module
    monkeypatch.setattr(sinks_module, "_json", None)          # TeeSink must not need json.loads
    by_dict = CollectingSink(keep_frames=False)
    _run(by_dict)
    by_text = TextSink()
    collect = CollectingSink(keep_frames=False, topics={"/apu/measurement", "/apu/posterior"})
    tee = TeeSink(by_text, collect)
    assert getattr(tee, "json_text", None) is None
    _run(tee)
    assert by_text.text == {}
    for topic in STEP_TOPICS:
        assert by_text.records[topic] == by_dict.records[topic]
    assert collect.records["/apu/measurement"] == by_dict.records["/apu/measurement"]
    assert collect.records["/apu/posterior"] == by_dict.records["/apu/posterior"]
    assert set(collect.records) == {"/apu/measurement", "/apu/posterior"}   # only what it asked for
    health_only = CollectingSink(keep_frames=False, topics={"/apu/health"})
    text_tee = TeeSink(TextSink(), health_only, TextSink())
    assert text_tee.json_text is not None
    _run(text_tee)
    assert [json.loads(x) for x in text_tee.sinks[2].text["/apu/posterior"]] == by_dict.records["/apu/posterior"]
    assert health_only.records == {"/apu/health": by_dict.records["/apu/health"]}


class RefusingSink(CollectingSink):
    """Wants only /apu/health: any other per-step record reaching it is an error."""

    def __init__(self):
        super().__init__(keep_frames=False, topics={"/apu/health"})

    def json(self, topic, t, obj):
        assert topic not in STEP_TOPICS, topic
        super().json(topic, t, obj)


def test_records_nobody_wants_are_not_built_and_decisions_do_not_change(monkeypatch):
    full = CollectingSink(keep_frames=False)
    _run(full)
    built = []
    monkeypatch.setattr(StepRecorder, "_measurement_record", lambda self, m: built.append(m) or {})
    refusing = RefusingSink()
    _run(refusing)
    assert built == []
    assert refusing.records["/apu/health"] == full.records["/apu/health"]
    assert full.records["/apu/health"]  # at least the change from COMM_FAULT once the ECU is complete
    # a reassigned sink is taken as it is (tests swap the sink after a warm-up)
    p = Pipeline(DB, CFG, NullSink(), ts_source="recorded")
    p.sink = CollectingSink(keep_frames=False)
    for f in FRAMES[:200]:
        p.on_frame(f)
    assert p.sink.records["/apu/measurement"]


def test_timeline_sink_keeps_the_last_posterior_behind_a_tee():
    by_dict = CollectingSink(keep_frames=False)
    _run(by_dict)
    timeline = TimelineSink()
    _run(TeeSink(TextSink(), timeline))
    assert timeline.last_posterior == by_dict.records["/apu/posterior"][-1]
    assert timeline.health == by_dict.records["/apu/health"]
    assert json.loads(json.dumps(timeline.last_posterior)) == timeline.last_posterior
