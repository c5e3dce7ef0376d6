"""What a healthy log looks like to the diagnosis: per step, the regime and the health estimates.

One pass of a recorded log through the gateway's own pipeline (DBC decode, E2E checks, assembly, EKF,
within-run signature) with a given configuration; the calibration fits the type's reference and the
classifier's healthy spreads on these samples. No simulator internals: only what the frames carry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gateway.diagnosis.reference import N_PHI, operating_point


@dataclass(frozen=True)
class LogSamples:
    """A log's steps as arrays (n steps). theta and signature in signature units."""

    source: str
    t: np.ndarray          # (n,) s
    mode: np.ndarray       # (n,) raw mode index
    start_c: np.ndarray    # (n,) the start coordinate (Diagnoser.start_coordinate), < 0 when not starting
    tau_start: np.ndarray  # (n,) s since the start began, < 0 when not starting
    phi: np.ndarray        # (n, N_PHI) operating-point regressors (reference.operating_point)
    theta: np.ndarray      # (n, 7) health parameters and delivered fuel flow
    settled: np.ndarray    # (n,) bool: a steady mode outside holds and settling (reference.AbsoluteTest)
    signature: np.ndarray  # (n, 7) the within-run signature
    fault_score: np.ndarray  # (n,) 1 - P(healthy)
    raised: tuple          # the fault codes raised in the run

    @property
    def steady(self) -> np.ndarray:
        return self.settled & np.isin(self.mode, (3.0, 4.0, 5.0))

    @property
    def starting(self) -> np.ndarray:
        return np.isin(self.mode, (1.0, 2.0)) & (self.start_c >= 0.0)


def collect(path, config: dict, problems: list | None = None) -> list[LogSamples]:
    """The log's samples, one LogSamples per time base (a jump of the frame time starts a new one)."""
    from gateway.contract import load_database
    from gateway.pipeline import CollectingSink, Pipeline
    from gateway.recording.logfiles import read_frames

    pipe = Pipeline(load_database(), config, CollectingSink(keep_frames=False, topics=set()),
                    listen_only=True, ts_source="recorded", trend=False)
    d = pipe.diagnoser
    inv_scale = 1.0 / np.asarray(config["signature"]["scale"], float)
    max_gap = float(config["assembly"]["max_gap_s"])
    runs: list[list] = [[]]

    def observe(m, step):
        run = runs[-1]
        if run and (m.t < run[-1][0] or m.t - run[-1][0] > max_gap):
            runs.append([])
        ul = d.held_inputs
        x = step.state
        theta = np.append(x[5:11], x[3]) * inv_scale
        phi = operating_point(ul[3], ul[4], d.oil_temp_c, ul[6], ul[7])
        runs[-1].append((m.t, ul[0], d.start_coordinate, ul[8], phi, theta, d.signature.settled(m.t),
                         step.signature, 1.0 - step.posterior_list[0]))

    pipe.observers.append(observe)
    for msg in read_frames(path, problems):
        pipe.on_frame(msg)
    pipe.finish()
    raised = tuple(sorted(d.alarms.raised_in_run))
    out = []
    for i, run in enumerate(r for r in runs if r):
        cols = list(zip(*run))
        out.append(LogSamples(f"{path}" + (f"#{i}" if i else ""), np.array(cols[0]), np.array(cols[1]),
                              np.array(cols[2]), np.array(cols[3]), np.array(cols[4]).reshape(-1, N_PHI),
                              np.array(cols[5]), np.array(cols[6], bool), np.array(cols[7]), np.array(cols[8]),
                              raised))
    return out
