"""APU type apu36: a second type that differs from apu131 in structure (start ramp, limiters, IGVs, oil
regulator, sensor noise shapes, ambient range), switched by its type file; apu131 stays as it was."""

from __future__ import annotations

import hashlib
import tomllib
from functools import lru_cache

import numpy as np
import pytest

from gateway.cli import main
from gateway.contract import FAULTS, MODES
from gateway.errors import UsageError
from sim.control import EngineControl
from sim.plant import TYPES_DIR, ApuPlant, load_apu_type
from sim.profiles import Profile
from sim.scenario import Scenario, random_scenario, run_scenario
from sim.sensors import SensorBank, bounded_wander, noise_shape, nominal_sigma, shaped_noise
from test_sim_frames import check_frames
from test_sim_plant import decoded, truth_array, window

RATED = 58000.0
TYPE = load_apu_type("apu36")
ECU = TYPE["ecu"]


@lru_cache(maxsize=None)
def run(**kw):
    return run_scenario(Scenario(apu_type=kw.pop("apu_type", "apu36"), **kw))


def modes_seen(res) -> list[str]:
    seen: list[str] = []
    for d in res.truth:
        m = MODES[int(d["mode"])]
        if not seen or seen[-1] != m:
            seen.append(m)
    return seen


def write_type(tmp_path, drop: dict[str, tuple[str, ...]] = {}, name: str = "variant") -> str:
    """apu36 with the keys in `drop` ({section: keys}; a section with no keys: the whole table) removed,
    written as a type file; its path."""
    with (TYPES_DIR / "apu36.toml").open("rb") as fh:
        ty = tomllib.load(fh)
    for sec, keys in drop.items():
        if not keys:
            ty.pop(sec)
        for k in keys:
            ty[sec].pop(k)
    extra = [e for e in ty["unit_spread"]["extra"] if e.split(".")[0] in ty and e.split(".")[1] in ty[e.split(".")[0]]]
    ty["unit_spread"]["extra"] = extra

    def value(v):
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)
    lines = []
    for sec, tab in ty.items():
        lines.append(f"[{sec}]")
        lines += [f"{k} = {value(v)}" for k, v in tab.items()]
    path = tmp_path / f"{name}.toml"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def plant_loop(ty: dict, profile: Profile, until_s: float, record=lambda t, plant, out: None) -> ApuPlant:
    """The ECU and one plant of the type (no spread) in `profile`'s ambient, as the scenario steps them."""
    plant = ApuPlant(ty, profile.inlet_temp_k, profile.ambient_pressure_kpa)
    ctrl = EngineControl(ty, profile, ApuPlant(ty).nominal_drag_nm)
    s = plant.state
    for k in range(int(round(until_s / 0.01)) + 1):
        o = ctrl.tick(k * 0.01, s.s_speed, s.s_egt)
        record(k * 0.01, plant, o)
        plant.advance(2, 0.005, o.fuel_cmd_kgh, o.starter_cmd_nm, o.generator_kw, o.bleed_pct)
    return plant


# ---------------------------------------------------------------- apu131 as it was
def _digest(res) -> str:
    h = hashlib.sha256()
    for f in res.frames:
        h.update(repr((f.timestamp, f.arbitration_id, bytes(f.data))).encode())
    h.update(repr(res.truth).encode())
    return h.hexdigest()[:16]


@pytest.mark.parametrize("kw, digest", [({"seed": 0}, "d1c2bff5d2992614"),
                                        ({"seed": 5, "jitter_ms": 0.5, "drop_rate": 0.01}, "90e89d543e5dc017")])
def test_apu131_frames_and_truth_are_as_before_the_type_switches(kw, digest):
    """sha256 of an apu131 healthy cycle's frames and truth, taken before the type switches were added
    (commit 86980dd): the switches' defaults leave apu131 byte for byte as it was. A deliberate change to
    apu131's plant, ECU or noise changes these, and then they are updated with it."""
    assert _digest(run_scenario(Scenario(**kw))) == digest


# ---------------------------------------------------------------- healthy cycles
@pytest.mark.parametrize("seed", [0, 4, 9, 11])
def test_healthy_cycles_run_start_to_shutdown_without_a_trip_and_valid_frames(seed):
    res = run(seed=seed)
    seen = modes_seen(res)
    assert seen[:2] == ["START", "ACCEL"] and {"RUN", "LOAD", "COOLDOWN"} <= set(seen)
    assert seen[-1] in ("SHUTDOWN", "OFF")
    t, mode = truth_array(res, "mode")
    shut = res.labels["profile"]["shutdown_at_s"]
    assert not np.any(mode[t < shut] == MODES.index("SHUTDOWN"))       # no auto-shutdown before the operator's
    assert res.labels["start_complete_s"] < 25.0
    _, n = truth_array(res, "rotor_speed")
    running = (mode == MODES.index("RUN")) | (mode == MODES.index("LOAD")) | (mode == MODES.index("COOLDOWN"))
    assert abs(np.median(n[running]) / RATED - 1.0) < 0.005
    assert n.max() < 1.04 * RATED
    _, egt = truth_array(res, "egt")
    assert egt.max() < float(ECU["egt_limit_run_k"])
    check_frames(res, 150.0)
    # nothing pinned at the top of its DBC range (the encoder clips there)
    for msg, sig, top in (("APU_EngineData1", "RotorSpeed", 65000), ("APU_Control", "FuelCommand", 120),
                          ("APU_EngineData1", "FuelFlow", 650), ("APU_EngineData2", "OilPressure", 650)):
        assert decoded(res, msg, sig)[1].max() < 0.99 * top, sig


def test_the_start_is_a_continuous_ramp_with_light_off_on_speed_and_its_own_cutout():
    res = run(seed=4)
    tc, sp = decoded(res, "APU_Control", "SpeedSetpoint")
    ramp = sp[(tc >= 2.5) & (tc <= 17.0)]
    assert len(np.unique(ramp)) > 200 and np.all(np.diff(ramp) >= 0)     # not a few plateaus
    a131 = decoded(run(seed=4, apu_type="apu131", duration_s=40.0), "APU_Control", "SpeedSetpoint")[1]
    assert len(np.unique(a131)) == 5
    assert np.interp(10.0, [2.5, 17.0], [7000.0, RATED]) == pytest.approx(sp[np.argmin(abs(tc - 10.0))], abs=2)
    t, n = truth_array(res, "rotor_speed")
    _, wf = truth_array(res, "fuel_flow")
    lit = t[np.argmax(wf > 0.0)]
    assert lit >= float(ECU["light_off_s"]) and np.interp(lit, t, n) >= float(ECU["light_off_speed"]) * RATED * 0.99
    _, starter = decoded(res, "APU_Control", "StarterOn")
    cut = tc[starter > 0].max()
    assert 0.46 * RATED < np.interp(cut, t, n) < 0.56 * RATED and cut < float(ECU["starter_cutout_time_s"])


# ---------------------------------------------------------------- oil regulator
def test_oil_pressure_rises_with_speed_then_is_flat_at_the_regulated_value(tmp_path):
    res = run(seed=4, noise_scale=0.0, mismatch=0.0)
    t, p = truth_array(res, "oil_pressure")
    _, n = truth_array(res, "rotor_speed")
    _, oil_t = truth_array(res, "oil_temp")
    reg = float(TYPE["oil"]["regulated_pressure_kpa"])
    hi = (n > 0.9 * RATED) & (t > 20.0) & (t < res.labels["profile"]["shutdown_at_s"])
    assert np.ptp(p[hi]) < 0.5 and abs(p[hi].mean() - reg) < 0.5       # flat over the run ...
    assert np.ptp(oil_t[hi]) > 30.0                                     # ... while the oil warms by > 30 degC
    low = (t > 3.0) & (t < 9.0)                                          # below the regulating speed: rises with speed
    assert np.corrcoef(n[low], p[low])[0, 1] > 0.99 and p[low].max() < reg - 50.0
    # without the regulator: the pump's pressure, well above and falling as the oil thins
    free = run_scenario(Scenario(seed=4, noise_scale=0.0, mismatch=0.0,
                                 apu_type=write_type(tmp_path, {"oil": ("regulated_pressure_kpa",)})))
    _, p_free = truth_array(free, "oil_pressure")
    assert p_free[hi].mean() > reg + 100.0 and np.ptp(p_free[hi]) > 5.0


# ---------------------------------------------------------------- IGVs
def test_igvs_follow_their_schedule_at_their_slew_rate_and_cost_torque(tmp_path):
    lc = TYPE["load_compressor"]
    step_t, bleed = 25.0, 60.0

    def loop(ty, tin):
        rows: list = []
        prof = Profile(duration_s=40.0, inlet_temp_k=tin, bleed_steps=[(step_t, bleed)])
        plant_loop(ty, prof, 40.0, lambda t, pl, o: rows.append((t, pl.state.fuel_flow, pl.state.igv)))
        return np.array(rows).T

    def rise(t, wf, after_s):
        """Share of the fuel's rise to the bleed step reached `after_s` after it."""
        before, final = wf[(t > 20.0) & (t < step_t)].mean(), wf[t > 38.0].mean()
        return (wf[np.argmin(abs(t - (step_t + after_s)))] - before) / (final - before), before

    t, wf, igv = loop(TYPE, 288.15)
    assert np.all(igv[t < step_t] == lc["igv_min_open"])
    cmd = lc["igv_min_open"] + (1 - lc["igv_min_open"]) * bleed / 100.0
    assert igv[-1] == pytest.approx(cmd)
    assert np.diff(igv).max() <= lc["igv_rate_per_s"] * 0.01 + 1e-12    # slewing, not a step
    reach = t[np.argmax(igv >= cmd - 1e-9)] - step_t
    assert reach == pytest.approx((cmd - lc["igv_min_open"]) / lc["igv_rate_per_s"], abs=0.05)
    # a hot day opens the vanes further for the same demand
    _, _, igv_hot = loop(TYPE, 318.15)
    assert igv_hot[-1] == pytest.approx(min(1.0, lc["igv_min_open"] + (1 - lc["igv_min_open"]) * bleed / 100.0
                                            * (318.15 / 288.15) ** lc["igv_temp_exponent"]))
    assert igv_hot[-1] > igv[-1] + 0.03
    # the shaft feels the vanes: the fuel follows the slew (without IGVs it follows the demand's step),
    # and closed vanes still cost torque (with no bleed, more fuel than without IGVs)
    t0, wf0, igv0 = loop(load_apu_type(write_type(tmp_path, {"load_compressor": ()})), 288.15)
    assert np.all(igv0 == 0.0)
    share, before = rise(t, wf, 0.3)
    share0, before0 = rise(t0, wf0, 0.3)
    assert share < 0.25 and share0 > 0.5
    assert before > before0 + 1.0


# ---------------------------------------------------------------- EGT limiter
def _hot_high(**kw) -> Profile:
    return Profile(duration_s=85.0, inlet_temp_k=323.0, ambient_pressure_kpa=61.6, generator_steps=[(32.0, 60.0)],
                   bleed_steps=[(34.0, 100.0)], **kw)


def test_running_egt_is_held_at_the_run_limit_by_shedding_bleed(tmp_path):
    limit = float(ECU["egt_limit_run_k"])
    kw = dict(duration_s=85.0, seed=2, noise_scale=0.0, mismatch=0.0, fault="egt_overtemp", onset_s=50.0,
              ramp_s=0.0, magnitude=150.0, profile=_hot_high())
    res = run_scenario(Scenario(apu_type="apu36", **kw))
    t, egt = truth_array(res, "egt")
    _, n = truth_array(res, "rotor_speed")
    tc, bleed = decoded(res, "APU_Control", "BleedDemand")
    assert egt[t < 50.0].max() < limit - 30.0                 # healthy: below at full power, hot and high
    late = t > 65.0
    assert np.all(egt[late] < limit + 3.0) and egt[late].mean() > limit - 15.0
    assert np.all(bleed[tc < 50.0][-10:] == 100.0) and 20.0 < bleed[tc > 65.0].mean() < 90.0   # bleed shed
    assert np.abs(n[late] / RATED - 1.0).max() < 0.01                                        # speed held
    off = run_scenario(Scenario(apu_type=write_type(tmp_path, {"ecu": ("egt_limit_run_k",)}), **kw))
    _, egt_off = truth_array(off, "egt")
    assert egt_off[late].mean() > limit + 40.0                # without the limit it runs on up
    assert np.all(decoded(off, "APU_Control", "BleedDemand")[1][tc > 65.0] == 100.0)


def test_the_egt_limiter_stops_a_hot_hung_start_and_without_it_the_egt_trip_does(tmp_path):
    limit, trip = float(ECU["egt_limit_start_k"]), float(ECU["egt_trip_k"])
    prof = Profile(duration_s=60.0, inlet_temp_k=323.0, ambient_pressure_kpa=104.0)
    kw = dict(duration_s=60.0, seed=2, noise_scale=0.0, mismatch=0.0, fault="hung_start", magnitude=0.7,
              profile=prof)
    res = run_scenario(Scenario(apu_type="apu36", **kw))
    t, egt = truth_array(res, "egt")
    _, mode = truth_array(res, "mode")
    assert egt.max() < limit + 20.0 and abs(egt[t > 30.0].mean() - limit) < 5.0
    assert not np.any(mode == MODES.index("SHUTDOWN"))
    off = run_scenario(Scenario(apu_type=write_type(tmp_path, {"ecu": ("egt_limit_start_k",)}), **kw))
    _, egt_off = truth_array(off, "egt")
    _, mode_off = truth_array(off, "mode")
    assert egt_off.max() > trip and np.any(mode_off == MODES.index("SHUTDOWN"))


# ---------------------------------------------------------------- sensor noise
def _noise(apu_type: str, sensor: str, count: int, period: float, seed: int = 1) -> np.ndarray:
    ty = load_apu_type(apu_type)
    bank = SensorBank(ty, {sensor: count}, np.random.default_rng(seed), 1.0, None, {sensor: period})
    return np.array(bank.sensors[sensor].noise)


def _lag1(x: np.ndarray) -> float:
    x = x - x.mean()
    return float(np.dot(x[1:], x[:-1]) / np.dot(x, x))


@pytest.mark.parametrize("sensor, period", [("egt", 0.01), ("oil_pressure", 0.02), ("rotor_speed", 0.01)])
def test_noise_is_coloured_with_a_bounded_slow_wander(sensor, period):
    se = TYPE["sensors"]
    sigma = nominal_sigma(TYPE, sensor)
    shape = noise_shape(TYPE, sensor, period)
    count = int(round(1800.0 / period))
    x = _noise("apu36", sensor, count, period)
    a = np.exp(-period / shape.tau_s)
    # coloured: lag-1 autocorrelation f * a (+ the wander's share), where white noise has ~0 (apu131)
    assert _lag1(x) == pytest.approx(shape.coloured_fraction * a, abs=0.12) and _lag1(x) > 0.3
    assert abs(_lag1(_noise("apu131", sensor, count, period))) < 0.03
    # the parts: unit-variance fast noise, and a wander that is slow (10-s means drift by about its
    # sd, bound / 2, and are correlated from one to the next) and never beyond the tolerance
    unit, wander = shaped_noise(np.random.default_rng(2).standard_normal(count), shape, np.random.default_rng(3))
    assert unit.std() == pytest.approx(1.0, rel=0.05)
    assert np.abs(wander).max() <= shape.wander_bound == float(se[f"{sensor}_wander"])
    block = int(round(10.0 / period))
    means = wander[: count // block * block].reshape(-1, block).mean(axis=1)
    assert 0.25 * shape.wander_bound < means.std() < 0.75 * shape.wander_bound
    assert _lag1(means) > 0.6          # slow: one 10-s mean tells the next (about exp(-10 s / tau_w))
    assert x.std() == pytest.approx(np.hypot(sigma, wander.std()), rel=0.15)


# ---------------------------------------------------------------- ambient range
def test_the_profiles_ambient_range_is_the_wide_one():
    rng = np.random.default_rng(0)
    profs = [random_scenario(rng, apu_type="apu36").profile for _ in range(200)]
    tin = np.array([p.inlet_temp_k for p in profs])
    pa = np.array([p.ambient_pressure_kpa for p in profs])
    assert 233.0 <= tin.min() < 240.0 and 316.0 < tin.max() <= 323.0
    assert 61.6 <= pa.min() < 66.0 and 100.0 < pa.max() <= 104.0
    assert max(v for p in profs for _, v in p.generator_steps) <= 60.0
    # the same seed draws apu131's profile within its own narrower range
    a131 = random_scenario(np.random.default_rng(0)).profile
    assert 250.0 <= a131.inlet_temp_k <= 320.0 and a131 != profs[0]


# ---------------------------------------------------------------- faults
DUR, ONSET, RAMP = 80.0, 45.0, 5.0


def _compare(fault, seed=3, **kw):
    h = run(seed=seed, duration_s=DUR)
    f = run(seed=seed, duration_s=DUR, fault=fault, onset_s=kw.pop("onset_s", ONSET), ramp_s=RAMP, **kw)
    return h, f


def _diff(h, f, name, lo, hi):
    t, a = truth_array(h, name)
    _, b = truth_array(f, name)
    return window(t, b - a, lo, hi)


def _reading_diff(h, f, msg, sig, lo):
    ts, a = decoded(h, msg, sig)
    _, b = decoded(f, msg, sig)
    return (b - a)[ts >= lo], (b - a)[ts < ONSET]


@pytest.mark.parametrize("fault", FAULTS)
def test_each_fault_moves_the_plant_or_sensor_as_on_apu131(fault):
    lo = ONSET + RAMP + 5.0
    if fault == "egt_overtemp":
        m = 60.0
        h, f = _compare(fault, magnitude=m)
        assert 0.5 * m < _diff(h, f, "egt", lo, DUR).mean() < 1.1 * m
        t, wf_h = truth_array(h, "fuel_flow")
        _, wf_f = truth_array(f, "fuel_flow")
        ratio = window(t, wf_f / np.maximum(wf_h, 1e-9), lo, DUR).mean()
        assert 1.0 + 0.6 * 0.0005 * m < ratio < 1.0 + 1.4 * 0.0005 * m          # a little more fuel ...
        assert abs(_diff(h, f, "rotor_speed", lo, DUR).mean()) < 20.0          # ... at the same speed
    elif fault == "hung_start":
        h, f = _compare(fault, magnitude=0.6, onset_s=0.0)
        assert f.labels["start_complete_s"] > h.labels["start_complete_s"] + 5.0
        t, n = truth_array(f, "rotor_speed")
        seg = window(t, n, 10.0, 18.0)
        assert seg.max() < 0.6 * RATED and np.ptp(seg) < 0.1 * RATED          # stalled below idle
    elif fault == "oil_pressure_drop":
        m = 60.0
        h, f = _compare(fault, magnitude=m)
        assert -1.1 * m < _diff(h, f, "oil_pressure", lo, DUR).mean() < -0.9 * m
        assert _diff(h, f, "oil_temp", DUR - 5.0, DUR).mean() > 0.5
    elif fault == "fuel_flow_anomaly":
        m = 0.10
        h, f = _compare(fault, magnitude=m)

        def ratio(res):
            tc, cmd = decoded(res, "APU_Control", "FuelCommand")
            t, wf = truth_array(res, "fuel_flow")
            sel = tc >= lo
            return float(np.mean(wf[np.rint((tc[sel] - t[0]) / 0.01).astype(int)]
                                 / (cmd[sel] / 100.0 * ECU["fuel_command_full_kgh"])))
        assert abs(ratio(f) / ratio(h) - (1 + m)) < 0.02
        assert abs(_diff(h, f, "rotor_speed", lo, DUR).mean()) < 20.0
    elif fault == "high_vibration":
        m = 2.0
        h, f = _compare(fault, magnitude=m)
        t, n = truth_array(f, "rotor_speed")
        expect = m * (window(t, n, lo, DUR) / RATED) ** 2
        assert np.abs(_diff(h, f, "vibration", lo, DUR) - expect).max() < 0.05 * m
    else:
        sigma = float(TYPE["sensors"]["egt_sigma_k"])
        h, f = _compare(fault, magnitude=4.0, sensor="egt", kind="bias")
        for name in ("rotor_speed", "egt", "oil_pressure", "fuel_flow", "vibration"):
            assert np.all(_diff(h, f, name, 0.0, DUR) == 0.0), name
        after, before = _reading_diff(h, f, "APU_EngineData1", "EGT", ONSET)
        assert np.all(before == 0.0) and np.allclose(after, 4.0 * sigma, atol=0.11)
    if fault not in ("hung_start", "sensor_fault"):
        for name in ("rotor_speed", "egt", "oil_pressure", "fuel_flow", "vibration"):
            assert np.all(_diff(h, f, name, 0.0, ONSET) == 0.0), name           # nothing before the onset


# ---------------------------------------------------------------- the command and bad type files
def test_sim_command_runs_the_type_and_its_help_lists_the_known_types(tmp_path, capsys):
    from gateway.recording.reader import iter_json
    out = tmp_path / "a36.mcap"
    assert main(["sim", "--apu-type", "apu36", "--duration", "5", "--seed", "2", "-o", str(out)]) == 0
    labels = list(iter_json(out, "/sim/labels"))
    assert labels[-1]["apu_type"] == "apu36"
    assert labels[-1]["profile"] == run(seed=2, duration_s=5.0).labels["profile"]
    with pytest.raises(SystemExit):
        main(["sim", "--help"])
    text = capsys.readouterr().out
    assert "apu131" in text and "apu36" in text
    assert main(["sim", "--apu-type", "apu99", "--duration", "1", "-o", str(tmp_path / "x.log")]) == 2
    err = capsys.readouterr().err
    assert "apu99" in err and "apu36" in err


@pytest.mark.parametrize("section, key, value, what", [("ecu", "start_schedule", '"spiral"', "start_schedule"),
                                                        ("ecu", "accel_limit_form", '"cubic"', "accel_limit_form"),
                                                        ("profile", "altitude_m", "[0, 4000]", "altitude_m")])
def test_a_bad_type_file_is_refused_naming_the_key(tmp_path, section, key, value, what):
    path = write_type(tmp_path)
    text = open(path).read().replace(f"[{section}]\n", f"[{section}]\n{key} = {value}\n", 1)
    text = text.replace(f'{key} = "ramp"\n', "").replace(f'{key} = "corrected"\n', "")
    open(path, "w").write(text)
    with pytest.raises(UsageError, match=what):
        run_scenario(Scenario(duration_s=1.0, apu_type=path))
