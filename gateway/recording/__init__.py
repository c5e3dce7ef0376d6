"""MCAP recording of a gateway run, readers that survive damage, and python-can file plugins.

    from gateway.recording import McapLog
    from gateway.recording import schemas          # JSON Schemas of the standard topics
    from gateway.recording.reader import iter_frames, iter_json, summary
    from gateway.recording.logfiles import read_frames, FileProblem
"""

from gateway.recording.writer import FRAMES_TOPIC, McapLog

__all__ = ["McapLog", "FRAMES_TOPIC"]
