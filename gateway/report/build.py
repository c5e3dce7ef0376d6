"""`build_report(log.mcap, out_dir)`: the figures and a markdown summary of one gateway log.

Reads the log once, sequentially (damage-tolerant, :mod:`gateway.recording.reader`), and
writes into out_dir:

- ``<parameter>.png`` for each measured parameter in the log (measured, EKF estimate ± 2σ,
  truth when /sim/truth is there), ``start.png`` (rotor speed over the start, Figure 1, when
  the log has a start), ``posteriors.png`` (Figure 2, beta and the onset), ``nis.png``;
- ``summary.md``: duration, frame and error counts (the last /gateway/stats), the fault-code
  timeline (/apu/health events with SPN/FMI), the injected fault (/sim/labels) and the
  detection delay, RMSE raw vs EKF against the truth (Table 1), NIS consistency.

Times in the summary are seconds since t0 = the first measurement vector's time. The
injected onset (/sim/labels ``onset_s``) is in the scenario's clock, which is the log's
clock for logs the simulator drives (frames start at 0); when the log's clock is far from
the scenario's (onset before the log starts), onset is taken relative to the labels' ``t``.

Detection delay (both are reported):
  alarm delay     = t(first "raised" event of the injected fault at or after onset) - onset
  posterior delay = t(first posterior of the injected fault >= beta at or after onset) - onset
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from gateway.contract import MEASURED_NAMES
from gateway.errors import UsageError
from gateway.evaluation.rmse import rmse_table
from gateway.recording.reader import FileProblem, iter_messages
from gateway.report import figures

TOPICS = ("/apu/measurement", "/apu/estimate", "/apu/innovation", "/apu/posterior", "/apu/health",
          "/gateway/stats", "/sim/truth", "/sim/labels")
REQUIRED = ("/apu/measurement", "/apu/estimate", "/apu/posterior")


def read_log(path: str | os.PathLike) -> tuple[dict[str, list[dict]], list[FileProblem]]:
    """{topic: [JSON objects in file order]} for the report's topics, and the problems met.

    Raises UsageError when the file cannot be read, is not an MCAP file, or lacks the
    topics a report needs (REQUIRED), naming the file and what is missing."""
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"{p}: no such file (give the .mcap log a gateway run, replay or demo wrote)")
    problems: list[FileProblem] = []
    data: dict[str, list[dict]] = {t: [] for t in TOPICS}
    for topic, log_time, raw in iter_messages(p, problems, TOPICS):
        try:
            data[topic].append(json.loads(raw))
        except ValueError as exc:
            problems.append(FileProblem(str(p), None, raw[:80].decode("utf-8", "replace"),
                                        f"{topic} message at log time {log_time} ns is not JSON: {exc}"))
    if problems and any("not an MCAP file" in pr.reason or "too short for MCAP" in pr.reason
                        for pr in problems[:1]):
        raise UsageError(f"{p}: not an MCAP file ({problems[0].reason}); `apugw report` reads the .mcap logs "
                         "of `apugw run`, `apugw replay` and `apugw demo` (for a .log/.asc/.blf, run "
                         "`apugw replay FILE --log OUT.mcap` first)")
    missing = [t for t in REQUIRED if not data[t]]
    if missing:
        damage = f"; reading stopped at: {problems[0]}" if problems else ""
        raise UsageError(f"{p}: the log has no messages on {', '.join(missing)}{damage}; a report needs the "
                         "gateway's topics (a raw frame recording, e.g. from `apugw sim` or `can.logger`, has "
                         "none: run `apugw replay FILE --log OUT.mcap` and report on OUT.mcap)")
    return data, problems


def _onset_abs(labels: dict | None, t_first: float) -> float | None:
    if not labels or labels.get("onset_s") is None or labels.get("fault") in (None, "healthy"):
        return None
    onset = float(labels["onset_s"])
    lt = labels.get("t")
    if onset < t_first - 1.0 and isinstance(lt, (int, float)):  # scenario clock != log clock
        onset += float(lt)
    return onset


def detection(health: list[dict], posteriors: list[dict], labels: dict | None, onset: float | None,
              beta: float) -> dict[str, Any]:
    """Detection of the injected fault: alarm and posterior delays, false alarms before onset,
    the faults raised (isolation)."""
    raised = [(h["t"], h["event"]) for h in health if h.get("event") and h["event"].get("kind") == "raised"]
    fault = (labels or {}).get("fault") or "healthy"
    out: dict[str, Any] = {"fault": fault, "onset": onset, "raised": [ev["fault"] for _, ev in raised]}
    if fault == "healthy" or onset is None:
        out["false_alarms"] = len(raised)
        out["alarm_delay_s"] = None
        out["posterior_delay_s"] = None
        return out
    out["false_alarms"] = sum(1 for t, _ in raised if t < onset)
    hit = next((t for t, ev in raised if t >= onset and ev["fault"] == fault), None)
    out["alarm_delay_s"] = None if hit is None else hit - onset
    first_any = next(((t, ev["fault"]) for t, ev in raised if t >= onset), None)
    out["first_alarm_after_onset"] = None if first_any is None else {"t": first_any[0], "fault": first_any[1]}
    p_hit = None
    for p in posteriors:
        if p["t"] >= onset and (p.get("posterior") or {}).get(fault, 0.0) >= beta:
            p_hit = p["t"]
            break
    out["posterior_delay_s"] = None if p_hit is None else p_hit - onset
    return out


def _fmt(x, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}f}"
    return str(x)


def build_report(mcap_path: str | os.PathLike, out_dir: str | os.PathLike, beta: float = 0.95,
                 nis_alpha: float = 0.01) -> dict[str, Any]:
    """Write the figures and summary.md of one log into out_dir; returns what was computed:

    {"summary": path, "figures": {name: path}, "t0", "duration_s", "vectors", "stats": last
     /gateway/stats or None, "labels": /sim/labels or None, "detection": {...}, "events": [...],
     "rmse": {name: {"raw", "ekf", "reduction_pct", "n"}} or None, "nis": {...}, "problems": [str]}
    """
    if not 0.0 < beta < 1.0:
        raise UsageError(f"--beta {beta}: the posterior threshold must be in (0, 1), e.g. 0.95")
    if not 0.0 < nis_alpha < 1.0:
        raise UsageError(f"--nis-alpha {nis_alpha}: the significance must be in (0, 1), e.g. 0.01")
    data, problems = read_log(mcap_path)
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{out}: cannot create the output folder: {exc.strerror or exc}") from exc

    meas, est, post = data["/apu/measurement"], data["/apu/estimate"], data["/apu/posterior"]
    truth = data["/sim/truth"] or None
    labels = data["/sim/labels"][0] if data["/sim/labels"] else None
    t0 = float(meas[0]["t"])
    t_last = max(float(meas[-1]["t"]), float(est[-1]["t"]), float(post[-1]["t"]))
    onset = _onset_abs(labels, t0)

    figs: dict[str, str] = {}
    present = [n for n in MEASURED_NAMES if any(m.get(n) is not None for m in meas)]
    for name in present:
        figs[name] = figures.plot_parameter(name, meas, est, truth, out / f"{name}.png", t0=t0)
    if "rotor_speed" in present and any(m.get("mode") in (1, 2, 1.0, 2.0) for m in meas):
        figs["start"] = figures.plot_start(meas, est, truth, out / "start.png", t0=t0)
    figs["posteriors"] = figures.plot_posteriors(post, beta, onset, out / "posteriors.png", t0=t0)
    nis_info: dict[str, Any] = {"steps": 0}
    if data["/apu/innovation"]:
        figs["nis"] = figures.plot_nis(data["/apu/innovation"], out / "nis.png", alpha=nis_alpha, t0=t0)
        t_n, nis, dof = figures.nis_series(data["/apu/innovation"])
        bound = figures.chi2_bound(dof, nis_alpha)
        nis_info = {"steps": int(len(nis)), "alpha": nis_alpha,
                    "above_fraction": float((nis > bound).mean()) if len(nis) else None,
                    "mean_nis": float(nis.mean()) if len(nis) else None,
                    "mean_dof": float(dof.mean()) if len(dof) else None}

    health = data["/apu/health"]
    stats = data["/gateway/stats"][-1] if data["/gateway/stats"] else None
    det = detection(health, post, labels, onset, beta)
    events = [dict(h["event"], t=h["t"], health_state=h.get("health_state")) for h in health if h.get("event")]
    rmse = rmse_table(meas, est, truth, names=[n for n in present if any(n in tr for tr in truth[:1])]) \
        if truth else None

    result: dict[str, Any] = {
        "log": str(mcap_path), "t0": t0, "duration_s": t_last - t0, "vectors": len(meas),
        "stats": stats, "labels": labels, "detection": det, "events": events, "health": health,
        "rmse": rmse, "nis": nis_info, "beta": beta, "figures": figs,
        "problems": [str(p) for p in problems],
    }
    summary = out / "summary.md"
    summary.write_text(render_summary(result), encoding="utf-8")
    result["summary"] = str(summary)
    return result


def render_summary(r: dict[str, Any]) -> str:
    """The markdown summary of a build_report result (times relative to t0)."""
    t0 = r["t0"]
    L: list[str] = [f"# apugw report: {Path(r['log']).name}", ""]
    L.append(f"- log: `{r['log']}`")
    L.append(f"- duration: {r['duration_s']:.2f} s ({r['vectors']} measurement vectors); "
             f"times below are seconds since t0 = {t0:.6f} s (log clock)")
    st = r["stats"]
    if st:
        errs = st.get("errors") or {}
        n_err = sum(int(v) for v in errs.values())
        L.append(f"- frames (last /gateway/stats at {st['t'] - t0:.2f} s): {st.get('frames_rx', 0)} received, "
                 f"{st.get('frames_tx', 0)} sent; errors {n_err}"
                 + (" (" + ", ".join(f"{k} {v}" for k, v in sorted(errs.items()) if v) + ")" if n_err else "")
                 + f"; unknown ids {st.get('unknown_ids', 0)}, id clashes {st.get('clashes', 0)}, "
                   f"dropped {st.get('dropped', 0)}, log errors {st.get('log_errors', 0)}")
    else:
        L.append("- frames: the log has no /gateway/stats")
    if r["problems"]:
        L.append(f"- log damage: {len(r['problems'])} problem(s); read up to the first: {r['problems'][0]}")
    L.append("")

    L += ["## Injected fault and detection", ""]
    lab, det = r["labels"], r["detection"]
    if lab is None:
        L.append("No /sim/labels in the log (not a simulated run): nothing to compare with.")
    elif det["fault"] == "healthy":
        L.append(f"Injected: none (healthy cycle, seed {lab.get('seed')}). "
                 f"Faults raised: {det['false_alarms']} (false alarms"
                 + (": " + ", ".join(det["raised"]) if det["raised"] else "") + ").")
    else:
        extra = ", ".join(f"{k} {lab[k]}" for k in ("sensor", "kind") if lab.get(k) is not None)
        L.append(f"- injected: **{det['fault']}** at {det['onset'] - t0:.2f} s, ramp {_fmt(lab.get('ramp_s'))} s, "
                 f"magnitude {_fmt(lab.get('magnitude'), 3)}" + (f", {extra}" if extra else "")
                 + f" (seed {lab.get('seed')})")
        L.append(f"- alarm delay: {_fmt(det['alarm_delay_s'])} s"
                 + ("" if det["alarm_delay_s"] is not None else " (the injected fault was never raised)"))
        L.append(f"- posterior delay (P({det['fault']}) >= beta = {r['beta']:g}): {_fmt(det['posterior_delay_s'])} s")
        fa = det.get("first_alarm_after_onset")
        if fa and fa["fault"] != det["fault"]:
            L.append(f"- first alarm after onset: {fa['fault']} at {fa['t'] - t0:.2f} s (isolation differs)")
        L.append(f"- false alarms before onset: {det['false_alarms']}")
    L.append("")

    L += ["## Fault events (/apu/health)", ""]
    if r["events"]:
        L += ["| t (s) | event | fault | SPN | FMI | OC | health state |", "|---:|---|---|---:|---:|---:|---|"]
        for e in r["events"]:
            L.append(f"| {e['t'] - t0:.2f} | {e['kind']} | {e['fault']} | {e['spn']} | {e['fmi']} | "
                     f"{e['occurrence_count']} | {e.get('health_state') or ''} |")
    else:
        L.append("No fault code was raised or cleared.")
    changes = [h for h in r["health"] if not h.get("event")]
    if changes:
        L += ["", "Health state changes: " + "; ".join(f"{h['t'] - t0:.2f} s {h['health_state']}" for h in changes)]
    L.append("")

    L += ["## RMSE against the truth (Table 1)", ""]
    if r["rmse"]:
        L += ["| parameter | raw | EKF | reduction % | samples |", "|---|---:|---:|---:|---:|"]
        for name, row in r["rmse"].items():
            unit = figures.UNITS.get(name, "")
            L.append(f"| {name} ({unit}) | {_fmt(row['raw'], 3)} | {_fmt(row['ekf'], 3)} | "
                     f"{_fmt(row['reduction_pct'], 1)} | {row['n']} |")
    else:
        L.append("No /sim/truth in the log: RMSE needs the simulator's truth.")
    L.append("")

    nis = r["nis"]
    L += ["## Filter consistency (NIS)", ""]
    if nis.get("steps"):
        L.append(f"{nis['steps']} updates; NIS above chi2_(1-{nis['alpha']:g})(dof) in "
                 f"{100 * nis['above_fraction']:.2f} % of them (about {100 * nis['alpha']:g} % expected when "
                 f"healthy and consistent); mean NIS {nis['mean_nis']:.2f} for mean dof {nis['mean_dof']:.2f}.")
    else:
        L.append("No /apu/innovation in the log.")
    L.append("")

    L += ["## Figures", ""]
    for name, path in r["figures"].items():
        L.append(f"- {name}: ![{name}]({Path(path).name})")
    L.append("")
    return "\n".join(L)


__all__ = ["build_report", "read_log", "detection", "render_summary", "TOPICS", "REQUIRED"]
