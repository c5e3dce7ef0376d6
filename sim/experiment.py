"""The paper's experiment: draw test cycles, run each through the CAN path and the gateway, score them.

Units and their history: the test cycles belong to `units` APUs of the type (each drawn once with the
unit-to-unit spread); every unit first runs `history` healthy cycles through the gateway, and those in
which no fault was raised become its healthy history (what `--unit SN` keeps in the trend store), which
the diagnosis' reference is narrowed by in the unit's test cycles. units = 0: every cycle a new unit
without history. Faults begin in every phase of a cycle (sim.faults.ONSET_PHASES): already there at
power-on, in the start, in running and load steps, in the cool-down.

Each cycle is its own bench-ECU scenario (its own seed, operating profile and ambient and, for a faulty
cycle, fault type, onset phase, onset and magnitude in the incipient ranges). Its frames are
DBC-encoded by the simulated ECU, decoded and diagnosed by the same `gateway.pipeline.Pipeline`
that runs live; the baselines observe the same measurement vectors. Nothing of the simulator's
floats reaches the estimator except through the frames.
"""

from __future__ import annotations

import itertools
import math
import os
from dataclasses import asdict, dataclass

import numpy as np

from gateway.contract import FAULTS, HYPOTHESES
from gateway.evaluation.metrics import CycleOutcome
from sim.faults import ONSET_PHASES


@dataclass
class Protocol:
    cycles: int = 120
    faulty: int = 40
    seed: int = 2026
    beta: float = 0.95
    mismatch: float = 0.03
    noise_scale: float = 1.0
    drop_rate: float = 0.0
    jitter_ms: float = 0.0
    duration_s: float = 150.0
    via_bus: bool = False
    units: int = 30
    history: int = 3
    apu_type: str = "apu131"
    phases: tuple = ONSET_PHASES


@dataclass
class CycleSpec:
    index: int
    seed: int
    fault: str | None
    unit: int = -1              # -1: a new unit of its own (no history)
    phase: str | None = None    # the onset phase of its fault
    role: str = "test"          # or "history": a healthy cycle of the unit before its test cycles
    magnitude: float | None = None   # the fault's magnitude (None: drawn in its incipient range)


def unit_seed(p: Protocol, unit: int) -> int:
    return int(np.random.SeedSequence([p.seed, 0x5E1A1, unit]).generate_state(1)[0])


def unit_file(p: Protocol, unit: int) -> str:
    """The unit's APU type file (drawn once from the type with the protocol's spread)."""
    from sim.degrade import unit_type_file
    return str(unit_type_file(p.apu_type, p.mismatch, unit_seed(p, unit)))


def draw_history(p: Protocol) -> list[CycleSpec]:
    """Every unit's healthy history cycles (seeds of their own, apart from the test cycles')."""
    out = []
    for u in range(p.units):
        for h in range(p.history):
            seed = int(np.random.SeedSequence([p.seed, 0x415, u, h]).generate_state(1)[0])
            out.append(CycleSpec(-1 - len(out), seed, None, u, None, "history"))
    return out


def draw_cycles(p: Protocol) -> list[CycleSpec]:
    """Faulty cycles spread evenly over the fault types, then healthy ones, shuffled; one seed each."""
    if not 0 <= p.faulty <= p.cycles:
        raise ValueError(f"--faulty {p.faulty} must be between 0 and --cycles {p.cycles}")
    rng = np.random.default_rng(p.seed)
    phases = list(p.phases)
    kinds = []
    for i in range(p.faulty):
        f = FAULTS[i % len(FAULTS)]
        kinds.append((f, "start" if f == "hung_start" else phases[(i // len(FAULTS)) % len(phases)]))
    kinds += [(None, None)] * (p.cycles - p.faulty)
    order = rng.permutation(len(kinds))
    seeds = rng.integers(0, 2**31 - 1, size=len(kinds))
    return [CycleSpec(i, int(seeds[i]), kinds[order[i]][0], i % p.units if p.units > 0 else -1, kinds[order[i]][1])
            for i in range(len(kinds))]


class ScoreTracker:
    """Max score, first crossing of beta at/after onset (with the fault named then), alarm episodes."""

    def __init__(self, beta: float | None, onset_s: float | None, clear: float = 0.5):
        """beta None: detection is the method's own decision (baselines); else score >= beta."""
        self.beta, self.onset, self.clear = beta, onset_s, clear
        self.score = 0.0
        self.detected_t = None
        self.isolated = None
        self.first_cross_isolated = None
        self.coded = None              # the first fault code raised at/after onset, and when
        self.coded_t = None
        self.alarms = 0
        self.fired = False
        self._above = False

    def update(self, t: float, score: float, named: str | None, fired: bool | None = None) -> None:
        if not math.isfinite(score):
            return
        if score > self.score:
            self.score = score
        if fired is None:
            fired = score >= self.beta
        if fired:
            self.fired = True
            if not self._above:
                self.alarms += 1
                self._above = True
                if self.first_cross_isolated is None:
                    self.first_cross_isolated = named
            if self.detected_t is None and (self.onset is None or t >= self.onset):
                self.detected_t = t
                self.isolated = named
        elif self.beta is None or score < self.clear:
            self._above = False

    def code(self, t: float, fault: str) -> None:
        """A fault code the gateway raised at t (its DM1 entry): the first one at/after onset names the
        fault, as a maintenance shop reads it; the score's crossing only says that there is one."""
        if self.coded is None and (self.onset is None or t >= self.onset):
            self.coded, self.coded_t = fault, t

    def outcome(self, truth: str, hours: float) -> CycleOutcome:
        iso = self.coded or (self.isolated if self.isolated is not None else self.first_cross_isolated)
        return CycleOutcome(truth=truth, score=self.score, detected_t=self.detected_t, isolated=iso,
                            coded_t=self.coded_t,
                            onset_s=self.onset, alarms=self.alarms, hours=hours, fired=self.fired)


def _method_score(step) -> tuple[float, str]:
    """Fault score 1 - P(healthy), the quantity the method's threshold rule tests against beta (a sensor
    fault's probability is spread over several mixture components), and the most probable fault."""
    p = step.posterior_list
    return 1.0 - p[0], HYPOTHESES[p.index(max(p[1:]), 1)]    # the first of the largest fault probabilities


def _stepper(bl) -> tuple:
    """(the baseline's step, whether it takes (m, diagnosis step) or m alone): a baseline that can
    reuse the method's own step (literal Bayes: the step's signature log-likelihoods, before the
    Diagnoser weighs or adds to them) takes both, the rest filter the measurement themselves."""
    if hasattr(bl, "step_with"):
        return bl.step_with, True
    return bl.step, False


def make_baselines(cfg) -> dict:
    from gateway.diagnosis import baselines as b
    return {name: cls(cfg) for name, cls in b.BASELINES.items()}


def _blocks(it, n: int):
    """Lists of the items of `it`, taken from it n at a time."""
    while True:
        block = list(itertools.islice(it, n))
        if not block:
            return
        yield block


def cycle_scenario(spec: CycleSpec, p: Protocol):
    """The cycle's scenario: its unit (or a new one), its profile, and its fault begun in its phase."""
    from dataclasses import replace

    from sim.faults import RAMP_RANGES, onset_in_phase
    from sim.scenario import _streams, random_scenario, resolve

    unit = dict(apu_type=unit_file(p, spec.unit), mismatch=0.0) if spec.unit >= 0 else \
        dict(apu_type=p.apu_type, mismatch=p.mismatch)
    sc = random_scenario(spec.seed, fault=spec.fault, duration_s=p.duration_s, noise_scale=p.noise_scale,
                         drop_rate=p.drop_rate, jitter_ms=p.jitter_ms, **unit)
    if spec.fault and spec.fault != "hung_start" and spec.phase is not None:
        key = "sensor_fault.drift" if sc.kind == "drift" else spec.fault
        rng = np.random.default_rng(np.random.SeedSequence([spec.seed, 0x0A5E7]))
        onset, ramp = onset_in_phase(spec.phase, rng, sc.profile, p.duration_s, RAMP_RANGES[key])
        sc = resolve(replace(sc, onset_s=onset, ramp_s=ramp))
    if spec.fault and spec.magnitude is not None:      # the drawn sign (fuel_flow_anomaly), the given size
        sc = resolve(replace(sc, magnitude=math.copysign(spec.magnitude, sc.magnitude or 1.0)))
    return sc


def run_cycle(spec: CycleSpec, p: Protocol, cfg: dict, traces: bool = False, history=None) -> dict:
    """One cycle through the CAN path and the gateway (history: its unit's UnitHistory). Plain data back."""
    from gateway.contract import load_database
    from gateway.evaluation.rmse import Table1Series
    from gateway.pipeline import CollectingSink, Pipeline
    from sim.scenario import ScenarioRun

    db = load_database()
    sc = cycle_scenario(spec, p)
    # Table 1's series come straight from the vectors and steps (Table1Series: the values the
    # pipeline would log); its records are collected only for the figures' trace cycles
    topics = {"/apu/measurement", "/apu/estimate", "/apu/posterior"} if traces else set()
    sink = CollectingSink(keep_frames=False, topics=topics)
    # listen-only and without the trend monitor: nothing reads the gateway's frames or the trend
    # records here, and the decisions do not depend on either
    pipe = Pipeline(db, cfg, sink, ts_source="recorded", listen_only=True, trend=False, unit_history=history)
    table1 = Table1Series(estimator_every_n=pipe.estimator_every_n)
    add_step = table1.add_step
    run = ScenarioRun(sc)
    onset = run.scenario.onset_s if spec.fault else None
    trackers = {"method": ScoreTracker(p.beta, onset)}
    baselines = make_baselines(cfg)
    for name in baselines:
        trackers[name] = ScoreTracker(None, onset)

    # (tracker update, the baseline's step, whether that step takes the method's step too)
    stepping = [(trackers[name].update, *_stepper(bl)) for name, bl in baselines.items()]
    method_update, method_code = trackers["method"].update, trackers["method"].code

    def observe(m, step):
        add_step(m, step)
        s, named = _method_score(step)
        t = m.t
        method_update(t, s, named)
        for e in step.events:
            if e.kind == "raised":
                method_code(t, e.fault)
        for update, baseline_step, with_step in stepping:
            out = baseline_step(m, step) if with_step else baseline_step(m)
            named = out.decision              # the fault it names when its own decision fired
            fired = named != "healthy" and named != "none" and named is not None
            update(t, float(out.score), named if fired else None, fired)

    pipe.observers.append(observe)
    truth = []
    frames = 0
    bus_pair = None
    if p.via_bus:
        import can
        ch = f"apugw-eval-{os.getpid()}-{spec.index}"
        bus_pair = (can.Bus(interface="virtual", channel=ch, preserve_timestamps=True),
                    can.Bus(interface="virtual", channel=ch, preserve_timestamps=True))
    on_frame, add_truth = pipe.on_frame, table1.add_truth
    try:
        # The simulator a block of items at a time (~2 min of a cycle), then the gateway over its frames:
        # the same frames in the same order as interleaved, and on this CPU ~15 % faster per cycle (each
        # phase keeps its own code and data in the caches); the block bounds the memory of a long --duration
        for block in _blocks(iter(run), 32768):
            for kind, item in block:
                if kind == "frame":
                    frames += 1
                    if bus_pair is not None:
                        bus_pair[0].send(item)
                        item = bus_pair[1].recv(0)
                    on_frame(item)
                elif kind == "truth":
                    add_truth(item)
                    if traces:
                        truth.append(item)
    finally:
        if bus_pair is not None:
            for b in bus_pair:
                b.shutdown()
    pipe.finish()
    labels = run.labels
    table = table1.table()
    hours = p.duration_s / 3600.0
    truth_name = spec.fault or "healthy"
    out = {
        "spec": asdict(spec),
        "labels": labels,
        "outcomes": {k: asdict(tr.outcome(truth_name, hours)) for k, tr in trackers.items()},
        "rmse": {k: {"sse": v["raw"] ** 2 * v["n"] if v["n"] else 0.0,
                     "sse_ekf": v["ekf"] ** 2 * v["n"] if v["n"] else 0.0, "n": v["n"]} for k, v in table.items()},
        "frames": {"sent": frames, "received": pipe.stats.frames_rx, "decoded": pipe.stats.decoded,
                   "errors": pipe.stats.error_total()},
        "raised": sorted(pipe.diagnoser.alarms.raised_in_run),
        "reference_record": (lambda r: r.as_dict() if r is not None else None)(pipe.diagnoser.reference.cycle_record()),
    }
    if traces:
        out["traces"] = {"measurement": sink.records.get("/apu/measurement", []),
                         "estimate": sink.records.get("/apu/estimate", []), "truth": truth,
                         "posterior": sink.records.get("/apu/posterior", [])}
    return out
