"""Diagnosis: fault signatures, the recursive Bayesian classifier, alarms and baselines (no I/O).

    from gateway.diagnosis import Diagnoser
    d = Diagnoser(load_config()); step = d.step(measurement_vector); d.set_comm_ok(False, t)
"""

from gateway.diagnosis.alarms import AlarmLatch, FaultEvent
from gateway.diagnosis.diagnoser import Diagnoser, DiagnosisStep

__all__ = ["Diagnoser", "DiagnosisStep", "AlarmLatch", "FaultEvent"]
