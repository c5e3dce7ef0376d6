"""MonitorState: what a bus monitor knows, built from CAN frames alone, and its text rendering.

Functional core of `apugw monitor`: `update(msg)` takes one python-can Message and
`render(width)` returns plain text lines; no I/O, no clock (time is the frames'
timestamps), so it is tested with frames encoded by cantools and works against any
gateway on the bus that speaks the DBC, this one or another:

- APU parameters from APU_EngineData1/2, APU_Control, APU_Ambient (raw 0xFFFF / 0xFF
  = not available, shown "n/a");
- health state, MAP hypothesis and its probability, active fault count, alarm latch,
  ECU comm from GW_HealthStatus; gateway state and counters from GW_Heartbeat;
- posteriors from the pages of GW_FaultProbabilities (ProbPage 0..2), estimates from the
  pages of GW_Estimates (EstPage 0..1), decoded by cantools' Database.decode_message;
- active fault codes from DM1 (PGN 65226, any source address), single frame or BAM
  multi-packet (see :mod:`gateway.monitor.j1939`), named from the fault catalogue when a
  code is one of ours;
- frames and frame rates per message, and errors: E2E CRC, rolling counter (lost,
  repeated, out of order), short DLC, decode failures, unknown ids, error frames, BAM.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

import can

from gateway.codec.e2e import counter_gap, crc_ok
from gateway.contract import (AUXILIARY, HYPOTHESES, INPUTS, MEASURED, cycle_time_s, e2e_data_id,
                              load_database)
from gateway.monitor.j1939 import PGN_DM1, PGN_DM2, BamAssembler, Dtc, parse_dm1, pgn_of

ECU_PARAMETERS = MEASURED + INPUTS + AUXILIARY          # (name, message, signal, unit)
ESTIMATE_SIGNAL = {sig + "Est": name for name, _, sig, _ in MEASURED}  # RotorSpeedEst -> rotor_speed
DM1_STALE_S = 3.5      # DM1 is sent every 1 s: three missed -> the codes shown are stale
J1939_PFS = (0xEC, 0xEB)


@dataclass
class MessageStats:
    """Frames of one message: count, the timestamps of the last few seconds, the last counter."""

    name: str
    arbitration_id: int
    cycle_s: float | None = None
    count: int = 0
    last_t: float | None = None
    times: deque = field(default_factory=lambda: deque(maxlen=4096))
    last_counter: int | None = None
    pages: int = 1           # multiplexed pages sent each cycle (nominal rate = pages / cycle)

    def rate(self, now: float, window_s: float) -> float:
        """Frames per second over the last window_s: (n - 1) / (t_n - t_1) of the frames in it."""
        ts = [t for t in self.times if t >= now - window_s]
        if len(ts) < 2 or ts[-1] <= ts[0]:
            return 0.0
        return (len(ts) - 1) / (ts[-1] - ts[0])


class MonitorState:
    """Decoded view of the bus. `update(msg)` for every frame, `render(width)` for the screen."""

    def __init__(self, db=None, rate_window_s: float = 2.0, catalogue: Any = None, channel: str | None = None):
        self.db = db if db is not None else load_database()
        self.rate_window_s = rate_window_s
        self.channel = channel
        self.catalogue = catalogue if catalogue is not None else _default_catalogue()
        self.by_id: dict[tuple[int, bool], Any] = {}
        self.j1939: dict[int, Any] = {}
        for m in self.db.messages:
            if m.is_extended_frame and ((m.frame_id >> 16) & 0xFF in J1939_PFS or pgn_of(m.frame_id) in (PGN_DM1, PGN_DM2)):
                self.j1939[pgn_of(m.frame_id)] = m
            else:
                self.by_id[(m.frame_id, m.is_extended_frame)] = m
        self.data_ids = {m.name: e2e_data_id(m) for m in self.db.messages}
        self.messages: dict[str, MessageStats] = {}
        self.signals: dict[str, dict[str, Any]] = {}      # message -> {signal: value or None (n/a)}
        self.posterior: dict[str, float] = {}
        self.posterior_t: dict[str, float] = {}
        self.estimates: dict[str, float | None] = {}
        self.health: dict[str, Any] = {}
        self.heartbeat: dict[str, Any] = {}
        self.dtcs: list[Dtc] = []
        self.lamps: dict[str, int] = {}
        self.dm1_t: float | None = None
        self.dm1_source: int | None = None
        self.dm2_dtcs: list[Dtc] = []     # previously active codes: DM2 answers a request (ours or a tool's)
        self.dm2_t: float | None = None
        self.dm2_source: int | None = None
        self.errors: Counter = Counter()
        self.frames = 0
        self.first_t: float | None = None
        self.last_t: float | None = None
        self.bam = BamAssembler()

    # ------------------------------------------------------------------------------- update
    def _stats(self, name: str, arbitration_id: int, cycle_s: float | None, t: float) -> MessageStats:
        st = self.messages.get(name)
        if st is None:
            st = self.messages[name] = MessageStats(name, arbitration_id, cycle_s)
            m = self._message_named(name)
            st.pages = _pages(m) if m is not None else 1
        st.count += 1
        st.last_t = t
        st.times.append(t)
        return st

    def update(self, msg: can.Message) -> None:
        """Take one frame: count it, check it, decode it into the view."""
        t = float(msg.timestamp or 0.0)
        self.frames += 1
        self.first_t = t if self.first_t is None else min(self.first_t, t)
        self.last_t = t if self.last_t is None else max(self.last_t, t)
        if msg.is_error_frame:
            self.errors["error_frame"] += 1
            return
        if msg.is_remote_frame:
            self.errors["remote_frame"] += 1
            return
        data = bytes(msg.data)
        if msg.is_extended_id and pgn_of(msg.arbitration_id) in self.j1939:
            self._j1939(msg.arbitration_id, data, t)
            return
        m = self.by_id.get((msg.arbitration_id, bool(msg.is_extended_id)))
        if m is None:
            self.errors["unknown_id"] += 1
            self._stats(f"0x{msg.arbitration_id:X}", msg.arbitration_id, None, t)
            return
        st = self._stats(m.name, m.frame_id, cycle_time_s(m), t)
        if len(data) < m.length:
            self.errors["dlc"] += 1
            return
        data_id = self.data_ids.get(m.name)
        if data_id is not None:
            if not crc_ok(data, data_id):
                self.errors["crc"] += 1
                return
            counter = data[1] & 0x0F
            if st.last_counter is not None:
                gap = counter_gap(st.last_counter, counter)
                if gap == -1:
                    self.errors["counter_repeat"] += 1
                elif gap == -2:
                    self.errors["counter_order"] += 1
                elif gap > 0:
                    self.errors["counter_lost"] += gap
            st.last_counter = counter
        try:
            raw = self.db.decode_message(m.frame_id, data, decode_choices=False, scaling=False)
        except Exception:  # noqa: BLE001 - cantools raises several kinds; all mean "undecodable"
            self.errors["decode"] += 1
            return
        values = self._scaled(m, raw)
        self.signals.setdefault(m.name, {}).update(values)
        if m.name == "GW_FaultProbabilities":
            for sig, v in values.items():
                if sig.startswith("P_") and v is not None:
                    self.posterior[sig[2:]] = v
                    self.posterior_t[sig[2:]] = t
        elif m.name == "GW_Estimates":
            for sig, v in values.items():
                if sig in ESTIMATE_SIGNAL:
                    self.estimates[ESTIMATE_SIGNAL[sig]] = v
        elif m.name == "GW_HealthStatus":
            self.health = dict(values, t=t)
        elif m.name == "GW_Heartbeat":
            self.heartbeat = dict(values, t=t)

    @staticmethod
    def _scaled(m, raw: dict) -> dict[str, Any]:
        """Raw values -> physical; the J1939 'not available' raw value (all ones, 8/16 bit) -> None."""
        out: dict[str, Any] = {}
        for sig in m.signals:
            if sig.name not in raw:
                continue
            r = raw[sig.name]
            if sig.length in (8, 16) and r == (1 << sig.length) - 1 and sig.name not in ("CRC",):
                out[sig.name] = None
                continue
            out[sig.name] = sig.conversion.raw_to_scaled(r, False)
        return out

    def _j1939(self, arbitration_id: int, data: bytes, t: float) -> None:
        pgn = pgn_of(arbitration_id)
        m = self.j1939[pgn]
        self._stats(m.name, arbitration_id, cycle_time_s(m), t)
        if pgn in (PGN_DM1, PGN_DM2):
            if len(data) < 8:
                self.errors["dlc"] += 1
                return
            try:  # single-frame DM1 through the DBC: SPN = DTC1_SPN_Low + (DTC1_SPN_High << 16)
                v = m.decode(data, decode_choices=False)
            except Exception:  # noqa: BLE001
                self.errors["decode"] += 1
                return
            lamps, _ = parse_dm1(data)
            d = Dtc(int(v["DTC1_SPN_Low"]) + (int(v["DTC1_SPN_High"]) << 16), int(v["DTC1_FMI"]),
                    int(v["DTC1_OC"]), int(v["DTC1_CM"]))
            dtcs = [] if (d.spn == 0 and d.fmi == 0) or (d.spn == 0x7FFFF and d.fmi == 0x1F) else [d]
            if pgn == PGN_DM2:
                self._set_dm2(dtcs, arbitration_id & 0xFF, t)
            else:
                self._set_dm1(lamps, dtcs, arbitration_id & 0xFF, t)
            return
        before = len(self.bam.problems)
        done = self.bam.feed(t, arbitration_id, data)
        for kind in self.bam.problems[before:]:
            self.errors[kind] += 1
        del self.bam.problems[:]
        if done is None:
            return
        sa, carried, payload = done
        if carried not in (PGN_DM1, PGN_DM2):
            return  # another multi-packet PGN (DM4, ...): not shown
        try:
            lamps, dtcs = parse_dm1(payload)
        except ValueError:
            self.errors["bam_malformed"] += 1
            return
        if carried == PGN_DM2:
            self._set_dm2(dtcs, sa, t)
        else:
            self._set_dm1(lamps, dtcs, sa, t)

    def _set_dm1(self, lamps: dict[str, int], dtcs: list[Dtc], sa: int, t: float) -> None:
        self.lamps, self.dtcs, self.dm1_source, self.dm1_t = lamps, dtcs, sa, t

    def _set_dm2(self, dtcs: list[Dtc], sa: int, t: float) -> None:
        self.dm2_dtcs, self.dm2_source, self.dm2_t = dtcs, sa, t

    # ------------------------------------------------------------------------------- render
    def value(self, name: str) -> Any:
        """Latest decoded value of an APU parameter (contract name), None if n/a, KeyError if never seen."""
        for n, msg, sig, _ in ECU_PARAMETERS:
            if n == name:
                return self.signals[msg][sig]
        raise KeyError(name)

    def _message_named(self, name: str):
        try:
            return self.db.get_message_by_name(name)
        except KeyError:
            return None

    def _choice(self, msg: str, sig: str, v: Any) -> str:
        if v is None:
            return "n/a"
        try:
            choices = self.db.get_message_by_name(msg).get_signal_by_name(sig).choices or {}
        except KeyError:
            choices = {}
        c = choices.get(int(v))
        return str(c) if c is not None else _num(v)

    def render(self, width: int = 100, now: float | None = None) -> list[str]:
        """The view as plain text lines of at most `width` characters."""
        width = max(int(width), 60)
        now = self.last_t if now is None else now
        L: list[str] = []
        errors = sum(self.errors.values())
        span = (self.last_t - self.first_t) if self.frames and self.last_t is not None else 0.0
        L.append(f"apugw monitor  frames {self.frames}" + ("" if self.frames else " (no frames yet)")
                 + f"  errors {errors}  over {span:.1f} s" + (f"  on {self.channel}" if self.channel else ""))

        L.append(_rule("APU (ECU frames)", width))
        ctl = self.signals.get("APU_Control", {})
        mode = self._choice("APU_Control", "Mode", ctl["Mode"]) if "Mode" in ctl else "-"
        starter = self._choice("APU_Control", "StarterOn", ctl["StarterOn"]) if "StarterOn" in ctl else "-"
        L.append(f"  mode {mode}   starter {starter}" + self._stale_note(("APU_EngineData1", "APU_EngineData2",
                                                                          "APU_Control", "APU_Ambient"), now))
        L.append(f"  {'parameter':<18}{'measured':>12}{'estimate':>12}  unit")
        for name, msg, sig, unit in ECU_PARAMETERS:
            if name in ("mode", "starter_on"):
                continue
            vals = self.signals.get(msg, {})
            meas = "-" if sig not in vals else ("n/a" if vals[sig] is None else _num(vals[sig]))
            est = ""
            if name in self.estimates:
                est = "n/a" if self.estimates[name] is None else _num(self.estimates[name])
            L.append(f"  {name:<18}{meas:>12}{est:>12}  {unit}")

        L.append(_rule("Health (GW_HealthStatus, GW_Heartbeat)", width))
        if self.health:
            h = self.health
            state = self._choice("GW_HealthStatus", "HealthState", h.get("HealthState"))
            hyp = self._choice("GW_HealthStatus", "MapHypothesis", h.get("MapHypothesis"))
            p = h.get("MapProbability")
            L.append(f"  health {state}   MAP {hyp} {_pct(p)}   active faults {_num(h.get('ActiveFaultCount'))}"
                     f"   alarm {'LATCHED' if h.get('AlarmLatched') else 'none'}"
                     f"   ECU comm {'ok' if h.get('EcuCommOk') else 'LOST'}"
                     + self._stale_note(("GW_HealthStatus",), now))
        else:
            L.append("  no GW_HealthStatus received (is a gateway on the bus?)")
        if self.heartbeat:
            hb = self.heartbeat
            L.append(f"  gateway {self._choice('GW_Heartbeat', 'GatewayState', hb.get('GatewayState'))}"
                     f"   log {self._choice('GW_Heartbeat', 'LogState', hb.get('LogState'))}"
                     f"   rx {_num(hb.get('RxFrameCount'))}   errors {_num(hb.get('ErrorCount'))}"
                     f"   id clashes {_num(hb.get('ClashCount'))}")

        L.append(_rule("Posteriors P(F_i | r) (GW_FaultProbabilities)", width))
        if self.posterior:
            bar_w = max(10, width - 34)
            for hname in HYPOTHESES:
                if hname not in self.posterior:
                    continue
                p = self.posterior[hname]
                n = int(round(max(0.0, min(1.0, p)) * bar_w))
                L.append(f"  {hname:<18}|{'#' * n}{' ' * (bar_w - n)}|{100 * p:7.2f} %")
        else:
            L.append("  no GW_FaultProbabilities received")

        L.append(_rule("Active fault codes (DM1)", width))
        if self.dm1_t is None:
            L.append("  no DM1 received")
        else:
            lit = [k for k, v in self.lamps.items() if v == 1]
            stale = now is not None and now - self.dm1_t > DM1_STALE_S
            L.append(f"  source 0x{self.dm1_source:02X}   lamps on: {', '.join(lit) if lit else 'none'}"
                     + (f"   (STALE: last DM1 {now - self.dm1_t:.1f} s ago)" if stale else ""))
            if not self.dtcs:
                L.append("  no active codes")
            for d in self.dtcs:
                L.append(f"  SPN {d.spn:<7} FMI {d.fmi:<2} OC {d.oc:<3} {self._code_name(d)}")

        L.append(_rule("Previously active fault codes (DM2, on request)", width))
        if self.dm2_t is None:
            L.append("  no DM2 seen (request it: cansend <bus> 18EAFFF9#CBFE00)")
        else:
            age = "" if now is None else f"   (answered {now - self.dm2_t:.1f} s ago)"
            L.append(f"  source 0x{self.dm2_source:02X}{age}")
            if not self.dm2_dtcs:
                L.append("  no previously active codes")
            for d in self.dm2_dtcs:
                L.append(f"  SPN {d.spn:<7} FMI {d.fmi:<2} OC {d.oc:<3} {self._code_name(d)}")

        L.append(_rule("Frames", width))
        L.append(f"  {'message':<22}{'id':>11}{'count':>9}{'fps':>9}{'nominal':>9}{'age s':>8}")
        for st in sorted(self.messages.values(), key=lambda s: s.arbitration_id):
            nominal = f"{st.pages / st.cycle_s:.1f}" if st.cycle_s else "-"
            age = f"{now - st.last_t:.2f}" if now is not None and st.last_t is not None else "-"
            L.append(f"  {st.name:<22}{'0x%X' % st.arbitration_id:>11}{st.count:>9}"
                     f"{st.rate(now if now is not None else 0.0, self.rate_window_s):>9.1f}{nominal:>9}{age:>8}")
        L.append(_rule("Errors", width))
        L.append("  " + ("  ".join(f"{k} {v}" for k, v in sorted(self.errors.items())) if self.errors else "none"))
        return [line[:width] for line in L]

    def _code_name(self, d: Dtc) -> str:
        entry = None
        if self.catalogue is not None:
            try:
                entry = self.catalogue.by_code(d.spn, d.fmi)
            except Exception:  # noqa: BLE001 - a foreign code is simply not ours
                entry = None
        if entry is None:
            return "(not in the APU fault catalogue)" if 520192 <= d.spn <= 524287 else ""
        return f"{entry.name} ({entry.ata})" if getattr(entry, "ata", "") else entry.name

    def _stale_note(self, names: tuple[str, ...], now: float | None) -> str:
        if now is None:
            return ""
        stale = []
        for n in names:
            st = self.messages.get(n)
            if st is not None and st.cycle_s and now - st.last_t > 3 * st.cycle_s:
                stale.append(n)
        return f"   (STALE: {', '.join(stale)})" if stale else ""


def _pages(m) -> int:
    """Number of multiplexer values (pages) of a multiplexed message, 1 otherwise."""
    ids = set()
    for sig in m.signals:
        if sig.multiplexer_ids:
            ids.update(sig.multiplexer_ids)
    return max(1, len(ids))


def _default_catalogue():
    try:
        from gateway.faults import FaultCatalogue
        return FaultCatalogue.default()
    except Exception:  # noqa: BLE001 - the monitor works without names for the codes
        return None


def _num(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "n/a"
        a = abs(v)
        return f"{v:.0f}" if a >= 1000 else f"{v:.1f}" if a >= 100 else f"{v:.2f}"
    return str(v)


def _pct(p: Any) -> str:
    return "n/a" if p is None else f"{100 * float(p):.1f} %"


def _rule(title: str, width: int) -> str:
    s = f"-- {title} "
    return s + "-" * max(0, width - len(s))


__all__ = ["MonitorState", "MessageStats", "ESTIMATE_SIGNAL"]
