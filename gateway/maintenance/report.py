"""Text of the fault reports: a cycle's faults (end of run) and a unit's history (`apugw faults history`)."""

from __future__ import annotations


def _num(v, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


def cycle_fault_line(f: dict, t0: float = 0.0) -> str:
    phases = ",".join(f.get("phases") or []) or "-"
    end = {"cleared": "cleared", "cleared_by_dm11": "cleared by DM11",
           "active_at_cycle_end": "active until the cycle ended (unobservable, not healthy)",
           "active": "still active"}.get(f["end"], f["end"])
    return (f"{f['fault']} ({f['ata']}, SPN {f['spn']} FMI {f['fmi']}, OC {f['occurrence_count']}): "
            f"{f['first_t'] - t0:.1f}-{f['last_t'] - t0:.1f} s, raised in {f['phase'] or '-'} (active in {phases}), "
            f"peak magnitude {_num(f.get('peak_magnitude'))}, peak P {_num(f.get('peak_probability'), '.3f')}; {end}")


def cycle_lines(summaries: list[dict], t0: float = 0.0) -> list[str]:
    """One line per cycle and per fault active in it."""
    out = []
    for s in summaries:
        faults = s["faults"]
        out.append(f"cycle {s['cycle']}: " + (f"{len(faults)} fault(s) active: " + ", ".join(f["fault"] for f in faults)
                                             if faults else "no fault active"))
        out.extend("  " + cycle_fault_line(f, t0) for f in faults)
        prev = s.get("previously_active") or []
        if prev:
            out.append("  previously active (DM2): " + ", ".join(f"{c['fault']} OC {c['count']}" for c in prev))
    return out


def faults_in(summaries: list[dict]) -> list[str]:
    """Names of the faults active in any of the cycles, in order of first raise."""
    seen = []
    for s in summaries:
        for f in s["faults"]:
            if f["fault"] not in seen:
                seen.append(f["fault"])
    return seen


def history_report(events: list[dict], cycles: list[dict], codes: list, freeze: dict, catalogue) -> list[str]:
    """`apugw faults history`: the codes as they stand, the per-cycle fault report, every event."""
    L = ["codes (active / previously active, occurrence count, lamp):"]
    if not codes:
        L.append("  none")
    for c in codes:
        e = catalogue[c.fault]
        L.append(f"  {c.fault:18s} {e.ata:18s} SPN {c.spn} FMI {c.fmi}  OC {c.count:3d}  "
                 f"{'ACTIVE' if c.active else 'previously active'}  lamp {e.lamp or '-'}  ({e.severity})")
    L.append("per-cycle fault report (ATA ref, fault, phase, time, count, freeze frame):")
    if not cycles:
        L.append("  no cycle recorded")
    for s in cycles:
        L.append(f"  cycle {s['cycle']} ({s.get('ended_by', '?')}, {len(s['faults'])} fault(s))")
        for f in s["faults"]:
            L.append(f"    {f['ata']:18s} {f['fault']:18s} phase {f['phase'] or '-':8s} t {f['first_t']:.1f}-"
                     f"{f['last_t']:.1f} s  OC {f['occurrence_count']}  peak magnitude {_num(f.get('peak_magnitude'))}")
            ff = freeze.get(f["fault"])
            if ff is not None and ff.get("cycle") == s["cycle"]:
                vals = ", ".join(f"{k} {_num(v, '.1f')}" for k, v in ff["values"].items())
                L.append(f"      freeze frame at {ff['t']:.1f} s, mode {ff['mode'] or '-'}: {vals}")
    L.append("events:")
    for ev in events:
        rec = ev["record"]
        what = rec.get("text") or (f"{ev['fault']} SPN {ev['spn']} FMI {ev['fmi']} OC {ev['oc']}"
                                   if ev["fault"] else "")
        src = "" if ev["source_address"] is None else f" from 0x{ev['source_address']:02X}"
        L.append(f"  cycle {ev['cycle']:3d}  t {ev['t']:10.2f} s  {ev['kind']:13s} {what}{src}"
                 + (f"  phase {ev['phase']}" if ev["phase"] else ""))
    return L
