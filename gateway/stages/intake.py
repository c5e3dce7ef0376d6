"""FrameIntake: one received frame's values, decoded and checked, to the assembler."""

from __future__ import annotations

import can


class FrameIntake:
    """Decode and check a frame of the ECU (or of another known message); its values to the assembler.

    Rules, counted by kind in `stats.errors` (the frame itself is already in the log):
    an id outside the DBC is `unknown_id`; an ECU frame sent as CAN FD is `fd_unexpected`; a wrong
    DLC or a failed E2E CRC is the decoder's problem kind; the rolling counter's verdict comes from
    the CounterMonitor, and a repeated frame (`counter_repeat`) carries no new sample; each signal
    out of its range or "not available" counts its kind and is left out. A frame whose timestamp
    is unusable is checked but its values are not used. The ECU's good frames go to the comm
    supervision.
    """

    def __init__(self, decoder, counters, assembler, comm, stats, ecu_names) -> None:
        self.decoder, self.counters, self.assembler = decoder, counters, assembler
        self.comm, self.stats, self.ecu_names = comm, stats, set(ecu_names)

    def vector(self, key: tuple, msg: can.Message, t: float, time_ok: bool):
        """The frame `msg` (key: (id, extended)) at time t: the vector it completes, or None."""
        st = self.stats
        fields = self.decoder.decode_fields(key, msg.data)
        if fields is None:
            st.unknown_ids += 1
            st.errors["unknown_id"] += 1
            return None
        name, values, invalid, problem, counter = fields
        st.per_message[name] += 1
        ecu = name in self.ecu_names
        if ecu and msg.is_fd:
            st.errors["fd_unexpected"] += 1
            return None
        if problem is not None:
            st.errors[problem] += 1
            return None
        if counter is not None:
            kind = self.counters.check(name, counter)
            if kind is not None:
                st.errors[kind] += 1
                if kind == "counter_repeat":
                    # a repeated frame carries no new sample; a stuck counter is a frozen ECU
                    return None
        for kind in invalid.values():
            st.errors[kind] += 1
        if not time_ok:
            return None
        st.decoded += 1
        if ecu:
            self.comm.good_frame(name, t)
        return self.assembler.add_values(name, t, values)
