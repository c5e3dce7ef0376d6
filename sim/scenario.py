"""A scenario: one APU cycle on the bench ECU, with or without a fault, as CAN frames plus ground truth.

    from sim.scenario import Scenario, run_scenario, iter_scenario, random_scenario
    sc = Scenario(duration_s=150, seed=7, fault="egt_overtemp", onset_s=60, magnitude=40)
    res = run_scenario(sc)        # res.frames (can.Message, time order), res.truth (dicts), res.labels
    for kind, obj in iter_scenario(sc): ...   # ("frame", can.Message) / ("truth", dict), time order

Randomness: the seed feeds independent streams (numpy SeedSequence children) for the profile, the
unit-to-unit spread, the sensor noise, the fault's default draws, the timestamp jitter and the frame
loss. So a faulty run and the same-seed healthy run share profile, unit and noise; jitter or loss do
not change the noise; the same scenario gives the same frames byte for byte.

Loop: the ECU task runs every 10 ms (control, then the frames due at this tick, sampled from the
state at the tick); the plant integrates at `plant_dt_s` (5 ms) in between.
"""

from __future__ import annotations

import heapq
import itertools
import math
import random
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Iterator

import can
import numpy as np

from gateway.contract import FAULTS
from gateway.errors import UsageError
from sim.control import EngineControl
from sim.ecu import TICK_S, EcuFrameEncoder
from sim.faults import FaultSpec, PlantFaults, check_fault, draw_fault
from sim.plant import HEALTHY, ApuPlant, draw_unit, load_apu_type
from sim.profiles import Profile, draw_profile, profile_limits
from sim.sensors import SensorBank

DEFAULT_DURATION_S = 150.0
_STREAMS = ("profile", "unit", "noise", "fault", "jitter", "drop")


@dataclass(frozen=True)
class Scenario:
    """Everything that defines a run. Fault fields left None are drawn from the seed (incipient ranges)."""

    duration_s: float = DEFAULT_DURATION_S
    seed: int = 0
    fault: str | None = None          # None/"healthy" or one of gateway.contract.FAULTS
    onset_s: float | None = None
    ramp_s: float | None = None
    magnitude: float | None = None
    sensor: str | None = None         # sensor_fault: rotor_speed | egt | oil_pressure | fuel_flow | vibration
    kind: str | None = None           # sensor_fault: bias | drift | stuck
    mismatch: float = 0.03            # unit-to-unit spread (sigma of the parameter scale), fraction
    noise_scale: float = 1.0          # multiplies every sensor noise sigma (0 = noise-free readings)
    jitter_ms: float = 0.0            # Gaussian timestamp jitter (sigma), ms; clipped at 3 sigma, order kept per id
    drop_rate: float = 0.0            # probability that a frame is lost on the bus
    t0: float = 0.0                   # timestamp of the first frame, s
    apu_type: str = "apu131"          # sim/types/NAME.toml, or a path
    plant_dt_s: float = 0.005         # plant integration step, s (2-5 ms)
    channel: str | None = None        # can.Message.channel of the frames
    profile: Profile | None = None    # None: drawn from the seed

    def __post_init__(self) -> None:
        validate(self)


def validate(sc: Scenario) -> None:
    """UsageError naming the option for a value out of range."""
    def bad(opt: str, v: Any, what: str) -> None:
        raise UsageError(f"{opt} {v}: {what}")
    if not (math.isfinite(sc.duration_s) and 0.1 <= sc.duration_s <= 86400.0):
        bad("--duration", sc.duration_s, "must be 0.1..86400 s")
    if not (0.0 <= sc.mismatch <= 0.2):
        bad("--mismatch", sc.mismatch, "must be a fraction 0..0.2")
    if not (0.0 <= sc.noise_scale <= 100.0):
        bad("--noise-scale", sc.noise_scale, "must be 0..100")
    if not (0.0 <= sc.jitter_ms <= 100.0):
        bad("--jitter-ms", sc.jitter_ms, "must be 0..100 ms")
    if not (0.0 <= sc.drop_rate < 1.0):
        bad("--drop-rate", sc.drop_rate, "must be a probability 0 <= p < 1")
    if not (0.002 - 1e-12 <= sc.plant_dt_s <= 0.005 + 1e-12) or abs(TICK_S / sc.plant_dt_s - round(TICK_S / sc.plant_dt_s)) > 1e-9:
        bad("plant_dt_s", sc.plant_dt_s, "must divide 10 ms and be 2..5 ms")
    if not isinstance(sc.seed, (int, np.integer)) or sc.seed < 0:
        bad("--seed", sc.seed, "must be an integer >= 0")
    if sc.fault not in (None, "healthy"):
        check_fault(sc.fault, sc.sensor if sc.sensor is not None else "rotor_speed",
                    sc.kind if sc.kind is not None else "bias", sc.ramp_s or 0.0, sc.onset_s or 0.0)
        if sc.fault == "sensor_fault" and sc.sensor is not None:
            check_fault(sc.fault, sc.sensor, sc.kind or "bias")
        if sc.fault == "sensor_fault" and sc.kind is not None:
            check_fault(sc.fault, sc.sensor or "rotor_speed", sc.kind)
        if sc.onset_s is not None and sc.onset_s > sc.duration_s:
            bad("--onset", sc.onset_s, f"is after the end of the run ({sc.duration_s} s)")
    if sc.magnitude is not None and not math.isfinite(sc.magnitude):
        bad("--magnitude", sc.magnitude, "must be a finite number")


def _draws(draw, block: int = 4096):
    """f() -> the next number of draw(size=block) blocks: the numbers one scalar draw() per value would give,
    in the same order, as Python floats (a numpy Generator fills an array element by element from its
    stream, as its scalar calls do), without a numpy call per value. For a run's own stream only: it
    draws up to a block ahead."""
    return itertools.chain.from_iterable(draw(size=block).tolist() for _ in itertools.repeat(None)).__next__


def _streams(seed: int) -> dict[str, np.random.Generator]:
    children = np.random.SeedSequence(int(seed)).spawn(len(_STREAMS))
    return {n: np.random.Generator(np.random.PCG64(c)) for n, c in zip(_STREAMS, children)}


def fault_spec(sc: Scenario) -> FaultSpec | None:
    """The scenario's fault with its missing fields drawn from the seed's fault stream."""
    if sc.fault in (None, "healthy"):
        return None
    return draw_fault(sc.fault, _streams(sc.seed)["fault"], sc.duration_s, onset_s=sc.onset_s, ramp_s=sc.ramp_s,
                      magnitude=sc.magnitude, sensor=sc.sensor, kind=sc.kind)


def resolve(sc: Scenario) -> Scenario:
    """The same scenario with every drawn quantity written out (fault fields and profile)."""
    spec = fault_spec(sc)
    prof = sc.profile or draw_profile(_streams(sc.seed)["profile"], sc.duration_s,
                                      profile_limits(load_apu_type(sc.apu_type)))
    if spec is None:
        return replace(sc, fault=None, profile=prof)
    return replace(sc, onset_s=spec.onset_s, ramp_s=spec.ramp_s, magnitude=spec.magnitude, sensor=spec.sensor,
                   kind=spec.kind, profile=prof)


def random_scenario(rng: np.random.Generator | int | None = None, fault: str | None = None,
                    duration_s: float = DEFAULT_DURATION_S, **overrides: Any) -> Scenario:
    """A scenario with a random seed (hence profile, unit, noise) and, for a fault, random onset/ramp/magnitude.

    rng: a numpy Generator, or an int seed for one; fault: None/"healthy", a fault name, or "random"
    (one of FAULTS). Onsets fall in 25-70 % of the duration after the start (hung_start: 0); magnitudes
    in the incipient ranges of sim.faults.MAGNITUDE_RANGES. `overrides` set any other Scenario field.
    """
    if not isinstance(rng, np.random.Generator):
        rng = np.random.default_rng(rng)
    seed = int(rng.integers(0, 2**31 - 1))
    if fault == "random":
        fault = FAULTS[int(rng.integers(len(FAULTS)))]
    if fault in (None, "healthy"):
        return resolve(Scenario(duration_s=duration_s, seed=seed, **overrides))
    spec = draw_fault(fault, rng, duration_s, sensor=overrides.pop("sensor", None), kind=overrides.pop("kind", None))
    sc = Scenario(duration_s=duration_s, seed=seed, fault=fault, onset_s=spec.onset_s, ramp_s=spec.ramp_s,
                  magnitude=spec.magnitude, sensor=spec.sensor, kind=spec.kind, **overrides)
    return resolve(sc)


@dataclass
class ScenarioResult:
    frames: list[can.Message] = field(default_factory=list)
    truth: list[dict] = field(default_factory=list)
    labels: dict = field(default_factory=dict)


class ScenarioRun:
    """Iterate over a scenario's frames and truth in time order; `labels` is complete once iterated."""

    def __init__(self, sc: Scenario, dbc_path=None) -> None:
        self.scenario = resolve(sc)
        self.dbc_path = dbc_path
        self.labels = self._labels(None)

    def _labels(self, start_complete: float | None) -> dict:
        sc = self.scenario
        return {
            "t": sc.t0, "fault": sc.fault or "healthy", "onset_s": sc.onset_s, "ramp_s": sc.ramp_s,
            "magnitude": sc.magnitude, "sensor": sc.sensor, "kind": sc.kind, "seed": int(sc.seed),
            "mismatch": sc.mismatch, "noise_scale": sc.noise_scale, "duration_s": sc.duration_s,
            "jitter_ms": sc.jitter_ms, "drop_rate": sc.drop_rate, "apu_type": sc.apu_type, "t0": sc.t0,
            "profile": sc.profile.as_dict() if sc.profile else None,
            "start_complete_s": start_complete,
        }

    def __iter__(self) -> Iterator[tuple[str, Any]]:
        sc = self.scenario
        rs = _streams(sc.seed)
        apu_type = load_apu_type(sc.apu_type)
        unit = draw_unit(apu_type, sc.mismatch, rs["unit"])
        prof: Profile = sc.profile  # type: ignore[assignment]
        plant = ApuPlant(unit, prof.inlet_temp_k, prof.ambient_pressure_kpa)
        # the start converter's assist schedule: the type's nominal drag at ISA (not this unit's, not
        # corrected for ambient: an electric starter does not weaken in thin air)
        nominal = ApuPlant(apu_type)
        ctrl = EngineControl(apu_type, prof, nominal.nominal_drag_nm)
        spec = fault_spec(sc)
        pf = PlantFaults(spec, float(unit["egt"]["far_gain_k"]), plant.full_power_far())
        enc = EcuFrameEncoder(self.dbc_path, sc.channel)
        n_ticks = int(round(sc.duration_s / TICK_S))
        per = {n: m.period_ticks for n, m in enc.msgs.items()}
        counts = {
            "rotor_speed": n_ticks // per["APU_EngineData1"] + 1, "egt": n_ticks // per["APU_EngineData1"] + 1,
            "fuel_flow": n_ticks // per["APU_EngineData1"] + 1,
            "oil_pressure": n_ticks // per["APU_EngineData2"] + 1, "oil_temp": n_ticks // per["APU_EngineData2"] + 1,
            "vibration": n_ticks // per["APU_EngineData2"] + 1,
            "inlet_temp": n_ticks // per["APU_Ambient"] + 1, "ambient_pressure": n_ticks // per["APU_Ambient"] + 1,
        }
        periods = {name: per[msg] * TICK_S for msg, names in (
            ("APU_EngineData1", ("rotor_speed", "egt", "fuel_flow")), ("APU_EngineData2", ("oil_pressure", "oil_temp",
             "vibration")), ("APU_Ambient", ("inlet_temp", "ambient_pressure"))) for name in names}
        sensors = SensorBank(apu_type, counts, rs["noise"], sc.noise_scale, spec, periods)
        # The readings, the same as Sensor.read gives, through Sensor.reader (a channel without a fault
        # adds its next noise sample by a C-level next() instead of read()'s index and fault checks)
        rd_speed, rd_egt, rd_fuel, rd_oil_p, rd_oil_t, rd_vib, rd_inlet, rd_amb = (
            sensors.sensors[n].reader() for n in ("rotor_speed", "egt", "fuel_flow", "oil_pressure", "oil_temp",
                                                  "vibration", "inlet_temp", "ambient_pressure"))
        # Each message's readings go to its frame function as arguments, in the order written below (no
        # dict per frame); a message other than the first three is the ambient one, as before.
        layout = {"APU_EngineData1": ("RotorSpeed", "EGT", "FuelFlow"),
                  "APU_EngineData2": ("OilPressure", "OilTemp", "Vibration"),
                  "APU_Control": ("Mode", "StarterOn", "SpeedSetpoint", "FuelCommand", "GeneratorLoad", "BleedDemand"),
                  "APU_Ambient": ("InletTemp", "AmbientPressure")}
        ED1, ED2, CTL, AMB = range(4)
        code = {"APU_EngineData1": ED1, "APU_EngineData2": ED2, "APU_Control": CTL}
        frame_fn = {n: enc.frame_function(n, layout.get(n, layout["APU_Ambient"]))
                    for n in enc.names}   # f(t, *values) -> can.Message
        offsets = {n: m.offset_s for n, m in enc.msgs.items()}
        sub = int(round(TICK_S / sc.plant_dt_s))
        dt = sc.plant_dt_s
        rated = plant.rated_rpm
        fuel_full = float(apu_type["ecu"]["fuel_command_full_kgh"])
        inlet_k, amb_kpa = prof.inlet_temp_k, prof.ambient_pressure_kpa
        jitter = sc.jitter_ms / 1000.0
        jit_rng, drop_rng = rs["jitter"], rs["drop"]
        jit_clip = 3.0 * jitter
        drop = sc.drop_rate
        # per-frame loss and jitter draws, taken in blocks (see _draws: the same numbers in the same order)
        drop_random = _draws(drop_rng.random)
        jit_normal = _draws(lambda size: jit_rng.normal(0.0, jitter, size=size))
        last_ts = {n: -math.inf for n in enc.names}
        heap: list[tuple[float, int, str, Any]] = []
        seq = 0
        s = plant.state
        t0 = sc.t0
        is_hung = spec is not None and spec.name == "hung_start"
        # FaultSpec.level is 0.0 before the onset and PlantFaults.effects is HEALTHY at a level <= 0: both
        # calls skipped there (most ticks), with the same values
        level_of = spec.level if spec is not None else None
        onset = spec.onset_s if spec is not None else math.inf
        effects = pf.effects
        tick = ctrl.tick
        advance = plant.advance
        # Without jitter the heap's order is known beforehand: a tick's frames go out in schedule order at
        # tt + offset (offsets non-decreasing in that order, all < TICK_S), and every item is popped within
        # its tick. So yield directly: the frames at offset 0 (timestamp == tt, pushed before the truth),
        # the truth, then the later frames -- the (timestamp, seq) order the heap gives. Checked to hold
        # exactly in floating point: offsets 0 or >= 1e-6 (|tt| < 2**32, an ulp <= 2**-20 < 1e-6, so
        # tt + offset > tt and tt + offset < tt + TICK_S), else the heap is used.
        offs = [offsets[n] for n in enc.names]
        direct = (not jitter and abs(t0) + sc.duration_s + 1.0 < 2.0 ** 32
                  and all(o == 0.0 or 1e-6 <= o <= TICK_S / 2 for o in offs)
                  and all(a <= b for a, b in zip(offs, offs[1:])))
        late: list[can.Message] = []
        cyc = max(per.values()) * 10   # periods divide this
        # per tick of the cycle: the messages due, each (code, frame function, offset, at offset 0, name)
        due_tab = [tuple((code.get(n, AMB), frame_fn[n], offsets[n], offsets[n] == 0.0, n) for n in enc.due(k))
                   for k in range(cyc)]
        for k in range(n_ticks + 1):
            t = k * TICK_S
            o = tick(t, s.s_speed, s.s_egt)
            if is_hung:
                level = 1.0 if ctrl.start_complete_s is None else 0.0
            else:
                level = 0.0 if t < onset else level_of(t)
            fx = HEALTHY if level <= 0.0 else effects(level)
            tt = t0 + t
            for c, frame, off, first, name in due_tab[k % cyc]:
                if c == ED1:
                    msg = frame(tt + off, rd_speed(s.s_speed * rated, t), rd_egt(s.s_egt, t),
                                rd_fuel(s.s_fuel_flow, t))
                elif c == ED2:
                    msg = frame(tt + off, rd_oil_p(s.s_oil_pressure, t), rd_oil_t(s.s_oil_temp, t),
                                rd_vib(s.vibration, t))
                elif c == CTL:
                    msg = frame(tt + off, o.mode, 1 if o.starter_on else 0, o.speed_setpoint_rpm,
                                o.fuel_cmd_kgh / fuel_full * 100.0, o.generator_kw, o.bleed_pct)
                else:
                    msg = frame(tt + off, rd_inlet(inlet_k, t), rd_amb(amb_kpa, t))
                if drop and drop_random() < drop:
                    continue
                if direct:
                    if first:
                        yield "frame", msg
                    else:
                        late.append(msg)
                    continue
                if jitter:
                    j = jit_normal()
                    j = jit_clip if j > jit_clip else (-jit_clip if j < -jit_clip else j)
                    ts = msg.timestamp + j
                    if ts <= last_ts[name]:
                        ts = last_ts[name] + 1e-6
                    last_ts[name] = msg.timestamp = ts
                heapq.heappush(heap, (msg.timestamp, seq, "frame", msg))
                seq += 1
            truth = {"t": tt, "rotor_speed": s.n * rated, "egt": s.egt, "oil_pressure": s.oil_pressure,
                     "fuel_flow": s.fuel_flow, "vibration": s.vibration, "oil_temp": s.oil_temp,
                     "fault_level": level, "mode": o.mode}
            if direct:
                yield "truth", truth
                for msg in late:
                    yield "frame", msg
                late.clear()
            else:
                heapq.heappush(heap, (tt, seq, "truth", truth))
                seq += 1
                horizon = tt + TICK_S - jit_clip
                while heap and heap[0][0] < horizon:
                    item = heapq.heappop(heap)
                    yield item[2], item[3]
            if k < n_ticks:
                advance(sub, dt, o.fuel_cmd_kgh, o.starter_cmd_nm, o.generator_kw, o.bleed_pct, fx)
        while heap:
            item = heapq.heappop(heap)
            yield item[2], item[3]
        self.labels = self._labels(ctrl.start_complete_s)


def iter_scenario(sc: Scenario, dbc_path=None) -> Iterator[tuple[str, Any]]:
    """("frame", can.Message) and ("truth", dict) in time order (streaming form of run_scenario)."""
    return iter(ScenarioRun(sc, dbc_path))


def run_scenario(sc: Scenario, dbc_path=None) -> ScenarioResult:
    run = ScenarioRun(sc, dbc_path)
    res = ScenarioResult()
    fr, tr = res.frames.append, res.truth.append
    for kind, obj in run:
        if kind == "frame":
            fr(obj)
        else:
            tr(obj)
    res.labels = run.labels
    return res


OTHER_NODE_IDS = tuple(range(0x6A0, 0x6B0))   # 16 ids of other nodes on the bus, none in the DBC


def with_other_nodes(frames: list[can.Message], rate: float = 8000.0, seed: int = 1) -> list[can.Message]:
    """The ECU's frames at their own times plus other nodes' frames (OTHER_NODE_IDS, random 8-byte
    payloads) evenly spaced between the first and the last, `rate` frames/s in all, in time order:
    the log of a loaded bus (8,000 frames/s is a fully loaded 1 Mbit/s bus)."""
    rng = random.Random(seed)
    t0, t1 = frames[0].timestamp, frames[-1].timestamp
    n = max(0, int((t1 - t0) * rate) - len(frames))
    other = [can.Message(timestamp=t0 + (t1 - t0) * i / n, arbitration_id=OTHER_NODE_IDS[i % len(OTHER_NODE_IDS)],
                         data=bytes(rng.randrange(256) for _ in range(8)), is_extended_id=False)
             for i in range(n)]
    return sorted(frames + other, key=lambda m: m.timestamp)


def scenario_dict(sc: Scenario) -> dict:
    d = asdict(sc)
    d["profile"] = sc.profile.as_dict() if sc.profile else None
    return d
