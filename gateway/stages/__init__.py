"""The pipeline's stages, each with one job (gateway.pipeline composes them):

    clock.FrameClock          frame intake's time base: which timestamps are usable, when it jumped
    intake.FrameIntake        a frame's values decoded and checked (DLC, E2E, counter, ranges), to the assembler
    comm.CommSupervisor       ECU communication: fresh good frames of every ECU message, no stuck counter
    schedule.TransmitSchedule the periodic frames and records: what falls due at a frame time
    dm1.dm1_messages          the DM1 frames of the latched codes (one frame, or BAM for more)
    steps.StepRecorder        the per-step records (measurement, estimate, innovation, posterior, health)
    stats.Stats               the counters and the /gateway/stats record (stats.MessageRates: frames/s)
    shell.ShellState          the shell's own health (log, kernel drops, transmit errors), an argument

They do no I/O: they take values and return values (the recorder hands records to the sink it
was given, the pipeline's only output).
"""

from gateway.stages.clock import FrameClock
from gateway.stages.comm import CommSupervisor
from gateway.stages.schedule import TransmitSchedule
from gateway.stages.shell import ShellState
from gateway.stages.stats import MessageRates, Stats
from gateway.stages.steps import StepRecorder

__all__ = ["CommSupervisor", "FrameClock", "MessageRates", "ShellState", "Stats", "StepRecorder", "TransmitSchedule"]
