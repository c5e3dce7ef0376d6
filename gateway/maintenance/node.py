"""The gateway's J1939 maintenance node: requests, clears and transfers, around the fault memory.

Frames in, frames out, no I/O of its own: the pipeline hands it the J1939 frames addressed to the
gateway (`wants(id)`: Request PGN 59904 to 0x80 or global, TP.CM to 0x80) and every diagnosis step
(`on_step`, an observer), lets frame time pass (`poll(t)`), and sends what comes back as (id, data).
Records go through `record(topic, t, obj)`, events through `event(t, kind, text)`; the history (a
FaultHistory, or None) is written at each raise, clear, clear request and cycle end.

Served PGNs: DM1 65226, DM2 65227, DM3 65228, DM4 65229, DM11 65235, SOFT 65242 (software
identification). Replies of up to 8 bytes are one frame; longer ones go by BAM after a global request
and by RTS/CTS to the requester after a destination-specific one (one transfer per requester; a second
request meanwhile gets "cannot respond", control byte 3). A destination-specific request for another
PGN gets a NACK; a global one is never NACKed. DM3 / DM11 are obeyed only with
[faults] allow_clear_from_bus (then ACK), else refused (NACK when destination-specific); every clear
request is an event and a history record with the requester's address.
"""

from __future__ import annotations

from gateway import __version__
from gateway.contract import MODES
from gateway.faults.dm1 import Dtc, bam_frames, dm1_payload
from gateway.maintenance import j1939 as tp
from gateway.maintenance import schemas
from gateway.maintenance.freeze import PGN_DM4, FreezeFrame, dm4_payload, freeze_frame_of
from gateway.maintenance.memory import FaultMemory

PGN_DM1, PGN_DM2, PGN_DM3, PGN_DM11, PGN_SOFT = 65226, 65227, 65228, 65235, 65242
PGN_NAMES = {PGN_DM1: "DM1", PGN_DM2: "DM2", PGN_DM3: "DM3", PGN_DM4: "DM4", PGN_DM11: "DM11", PGN_SOFT: "SOFT"}


class MaintenanceNode:
    def __init__(self, config: dict, catalogue, alarms, record, event, history=None, unit: str | None = None,
                 address: int = tp.GATEWAY_ADDRESS, listen_only: bool = False):
        """listen_only: a gateway that transmits nothing cannot acknowledge, so it obeys no clear either."""
        fc = config.get("faults", {})
        self.listen_only = listen_only
        self.allow_clear = bool(fc.get("allow_clear_from_bus", False)) and not listen_only
        self.silence_s = float(fc.get("cycle_end_silence_s", 5.0))
        self.address, self.unit, self.history = address, unit, history
        self.alarms, self.record, self.event = alarms, record, event
        self.memory = FaultMemory(catalogue)
        self.sessions: dict[int, tp.RtsCtsSender] = {}
        self.alarms_reset = False         # set when the latch was reset: the pipeline sends DM1 again
        self.summaries: list[dict] = []   # this run's cycle summaries
        self.cycle = 1
        if history is not None:
            codes, freeze = history.memory()
            self.memory.load(codes, {f: FreezeFrame(**{k: v for k, v in d.items() if k != "cycle"})
                                     for f, d in freeze.items()})
            self.cycle = history.next_cycle()
            self.alarms.occurrences.update(self.memory.counts())   # OC carries on across restarts
        self._handlers = {PGN_DM1: self._dm1, PGN_DM2: self._dm2, PGN_DM4: self._dm4, PGN_SOFT: self._soft,
                          PGN_DM3: self._clear, PGN_DM11: self._clear}

    @staticmethod
    def channels() -> dict:
        return {"/apu/cycle_summary": schemas.cycle_summary(), "/apu/freeze_frame": schemas.freeze_frame()}

    # -- the diagnosis ----------------------------------------------------------------------
    def on_step(self, m, step) -> None:
        last = self.memory.last_t
        if last is not None and self.memory.cycle_start is not None and step.t - last >= self.silence_s:
            self.end_cycle(last, "ecu_silent")      # a replay's silence: the next frame comes much later
        _, _, u, u_valid = m.lists()
        mode = MODES[int(u[0])] if u_valid[0] and u[0] == u[0] and 0 <= int(u[0]) < len(MODES) else None
        firsts = {ev.fault for ev in self.memory.on_step(step.t, mode, step)}
        for ev in step.events:
            freeze = None
            if ev.fault in firsts:
                ff = freeze_frame_of(ev, m, step)
                self.memory.freeze[ev.fault] = ff
                freeze = dict(ff.as_dict(), cycle=self.cycle)
                self.record("/apu/freeze_frame", ev.t, freeze)
            if self.history is not None:
                self.history.event(ev.t, self.cycle, ev.kind, ev.as_dict(), code=self.memory.codes.get(ev.fault),
                                   phase=mode, freeze=freeze)

    def poll(self, t: float) -> list[tuple[int, bytes]]:
        """Frame time passes: transfers that timed out are aborted; a silent ECU ends the cycle."""
        out = []
        for sa, s in list(self.sessions.items()):
            out.extend(s.poll(t))
            if s.end is not None:
                self._ended(t, s)
        last = self.memory.last_t
        if self.memory.cycle_start is not None and last is not None and t - last >= self.silence_s:
            self.end_cycle(last, "ecu_silent")
        return out

    def end_cycle(self, t: float, ended_by: str) -> dict:
        """The APU's cycle is over: its codes become previously active, its summary is written."""
        summary = dict(self.memory.end_cycle(t), t=t, unit=self.unit, cycle=self.cycle, ended_by=ended_by)
        self.record("/apu/cycle_summary", t, summary)
        if self.history is not None:
            self.history.end_cycle(self.cycle, summary)
        self.summaries.append(summary)
        self.cycle += 1
        if ended_by == "ecu_silent" and getattr(self.alarms, "latched", None):
            self.alarms.latched.clear()     # the next cycle raises what it sees again (OC + 1)
            self.alarms_reset = True
        return summary

    def finish(self, t: float) -> None:
        if self.memory.cycle_start is not None:
            self.end_cycle(t, "end_of_run")

    # -- the bus ----------------------------------------------------------------------------
    def wants(self, arbitration_id: int) -> bool:
        pf, da = tp.pf_of(arbitration_id), (arbitration_id >> 8) & 0xFF
        if pf == tp.PF_REQUEST:
            return da == self.address or da == tp.GLOBAL
        return pf == tp.PF_TP_CM and da == self.address

    def on_frame(self, t: float, arbitration_id: int, data: bytes) -> list[tuple[int, bytes]]:
        sa = arbitration_id & 0xFF
        if sa == self.address:
            self.event(t, "j1939_own_address", f"frame 0x{arbitration_id:08X} from the gateway's own address "
                                               f"0x{sa:02X} (another node, or an address clash); ignored")
            return []
        if tp.pf_of(arbitration_id) == tp.PF_TP_CM:
            s = self.sessions.get(sa)
            if s is None:
                return []
            out = s.on_cm(t, data)
            if s.end is not None:
                self._ended(t, s)
            return out
        if len(data) < 3:
            self.event(t, "j1939_malformed", f"request 0x{arbitration_id:08X} from 0x{sa:02X} with {len(data)} "
                                             "data bytes (3 needed: the PGN); ignored")
            return []
        pgn, dest = tp.pgn_from(data), tp.destination_of(arbitration_id) != tp.GLOBAL
        handler = self._handlers.get(pgn)
        if handler is None:
            return [tp.acknowledgment(tp.NACK, pgn, sa)] if dest else []
        return handler(t, sa, dest, pgn)

    def _ended(self, t: float, s: tp.RtsCtsSender) -> None:
        del self.sessions[s.da]
        if s.end.outcome != "done":
            self.event(t, "j1939_transfer", f"RTS/CTS transfer of {PGN_NAMES.get(s.pgn, s.pgn)} to 0x{s.da:02X} "
                                            f"{s.end.outcome} (abort reason {s.end.reason})")

    def _reply(self, t: float, sa: int, dest: bool, pgn: int, payload: bytes) -> list[tuple[int, bytes]]:
        if len(payload) <= 8:
            return [(tp.j1939_id(pgn), payload)]
        if not dest:
            return bam_frames(payload, pgn)
        if sa in self.sessions:
            return [tp.acknowledgment(tp.CANNOT_RESPOND, pgn, sa)]
        s = self.sessions[sa] = tp.RtsCtsSender(sa, pgn, payload)
        return s.start(t)

    def dtcs(self, active: bool) -> list[Dtc]:
        codes = self.memory.active() if active else self.memory.previously_active()
        return [Dtc(c.spn, c.fmi, c.count) for c in codes]

    def _dm1(self, t, sa, dest, pgn):
        return self._reply(t, sa, dest, pgn, dm1_payload(self.dtcs(True), self.memory.lamps()))

    def _dm2(self, t, sa, dest, pgn):
        return self._reply(t, sa, dest, pgn, dm1_payload(self.dtcs(False), self.memory.lamps()))

    def _dm4(self, t, sa, dest, pgn):
        order = [c.fault for c in self.memory.active() + self.memory.previously_active()]
        frames = [self.memory.freeze[f] for f in order if f in self.memory.freeze]
        return self._reply(t, sa, dest, pgn, dm4_payload(frames))

    def _soft(self, t, sa, dest, pgn):
        return self._reply(t, sa, dest, pgn, b"\x01" + f"apu-gateway*{__version__}*".encode("ascii"))

    def _clear(self, t, sa, dest, pgn):
        which = PGN_NAMES[pgn]
        erased: list[str] = []
        if self.allow_clear:
            erased = self.memory.clear_previous() if pgn == PGN_DM3 else self.memory.clear_active(t)
            for f in erased:
                self.alarms.occurrences.pop(f, None)
            if pgn == PGN_DM11:
                self.alarms.latched.clear()
                self.alarms_reset = True
        how = "destination-specific" if dest else "global"
        text = (f"{which} clear request from 0x{sa:02X} ({how}): "
                + (f"obeyed, {len(erased)} code(s) erased{': ' + ', '.join(erased) if erased else ''}"
                   if self.allow_clear else "refused (" + ("listen-only" if self.listen_only else
                                                           "[faults] allow_clear_from_bus is false") + ")"))
        self.event(t, "clear_request", text)
        if self.history is not None:
            self.history.event(t, self.cycle, "clear_request",
                               {"request": which, "source_address": sa, "destination_specific": dest,
                                "obeyed": self.allow_clear, "erased": erased, "text": text},
                               source_address=sa, erase=erased)
        if self.allow_clear:
            return [tp.acknowledgment(tp.ACK, pgn, sa)]
        return [tp.acknowledgment(tp.NACK, pgn, sa)] if dest else []
