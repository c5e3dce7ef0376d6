"""Bench ECU speed: simulated seconds per wall second.

sim_realtime_factor: one 150 s cycle written to an .mcap file (plant + ECU + noise + DBC encoding +
E2E CRC + /can/frames and /sim/truth), beside the plant and ECU control alone (no frames) as baseline.
sim_cycle_cpu_s: CPU seconds of run_scenario (frames in memory) per 150 s cycle.
"""


import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


from bench.figure import Figure  # noqa: E402 (after the path is set)


def _plant_only(duration: float) -> float:
    from sim.control import EngineControl
    from sim.plant import ApuPlant, load_apu_type
    from sim.profiles import Profile
    ty = load_apu_type()
    prof = Profile(duration_s=duration, generator_steps=[(40, 60), (70, 90)], bleed_steps=[(50, 80), (90, 0)],
                   cooldown_at_s=110, shutdown_at_s=130)
    plant = ApuPlant(ty)
    ctrl = EngineControl(ty, prof, plant.nominal_drag_nm)
    t0 = time.perf_counter()
    for k in range(int(duration / 0.01)):
        o = ctrl.tick(k * 0.01, plant.state.s_speed)
        plant.advance(2, 0.005, o.fuel_cmd_kgh, o.starter_cmd_nm, o.generator_kw, o.bleed_pct)  # as the scenario
    return time.perf_counter() - t0


def run(quick: bool = False) -> list:
    from gateway.cli import main
    from sim.scenario import Scenario, run_scenario
    duration = 150.0
    reps = 1 if quick else 3
    plant_s = min(_plant_only(duration) for _ in range(reps))
    with tempfile.TemporaryDirectory() as d:
        walls = []
        for i in range(reps):
            out = Path(d) / f"c{i}.mcap"
            t0 = time.perf_counter()
            main(["sim", "--duration", str(duration), "--seed", str(i), "-o", str(out)])
            walls.append(time.perf_counter() - t0)
        file_s = min(walls)
    cpus = []
    for i in range(reps):
        c0 = time.process_time()
        run_scenario(Scenario(duration_s=duration, seed=i))
        cpus.append(time.process_time() - c0)
    return [
        Figure("sim_realtime_factor", duration / file_s, "sim_plant_only_realtime_factor", duration / plant_s,
               "150 s cycle to .mcap vs plant+ECU control without frames"),
        Figure("sim_cycle_cpu_s", min(cpus), None, None, "run_scenario of a 150 s cycle, frames in memory"),
    ]


if __name__ == "__main__":
    for f in run(quick="--quick" in sys.argv):
        print(f)
