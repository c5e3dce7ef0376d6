"""`apugw monitor`: a live terminal view of the APU and of any gateway on the bus, decoded from the frames.

    from gateway.monitor import MonitorState
    state = MonitorState(db)        # db: cantools Database of dbc/apu.dbc (default: the shipped one)
    state.update(msg)               # every can.Message
    lines = state.render(width)     # plain text, no I/O
"""

from gateway.monitor.state import MonitorState

__all__ = ["MonitorState"]
