"""Detection metrics over test cycles: confusion, rates, ROC and AUC, isolation, delays, false alarms.

A cycle is summarised by a `CycleOutcome` per method: its score (the largest
fault probability it reached, the quantity the threshold beta is applied to),
the first time the score passed beta with the fault it named then, and the
number of separate alarms. From these, for a threshold beta:

    TP = faulty cycles with score >= beta, FN = faulty cycles below,
    FP = healthy cycles with score >= beta, TN = healthy cycles below,
    accuracy = (TP + TN) / N, sensitivity = TP / (TP + FN), specificity = TN / (TN + FP),
    PPV = TP / (TP + FP), NPV = TN / (TN + FN).

The ROC sweeps beta over every score that occurs (plus 0 and +inf), and the
AUC is the trapezoidal integral of TPR over FPR.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class CycleOutcome:
    truth: str                       # injected fault name, "healthy" if none
    score: float                     # max over the cycle of the method's fault score
    detected_t: float | None = None  # first time the score reached beta (s, cycle time)
    isolated: str | None = None      # fault named: the first code raised at/after onset, else at detection
    coded_t: float | None = None     # when that code was raised (s, cycle time; None: no code)
    onset_s: float | None = None     # injected onset
    alarms: int = 0                  # separate alarm episodes at beta (false alarms on healthy cycles)
    hours: float = 0.0               # operating time covered by the cycle
    fired: bool | None = None        # the method's own decision fired (None: use score >= beta)


def _ratio(a: float, b: float) -> float:
    return float(a / b) if b else float("nan")


def flagged(o: CycleOutcome, beta: float | None) -> bool:
    """Whether the cycle counts as faulty: score >= beta, or (beta None) the method's own decision."""
    if beta is None:
        return bool(o.fired) if o.fired is not None else False
    return o.score >= beta


def confusion(outcomes: list[CycleOutcome], beta: float | None) -> dict:
    tp = sum(1 for o in outcomes if o.truth != "healthy" and flagged(o, beta))
    fn = sum(1 for o in outcomes if o.truth != "healthy" and not flagged(o, beta))
    fp = sum(1 for o in outcomes if o.truth == "healthy" and flagged(o, beta))
    tn = sum(1 for o in outcomes if o.truth == "healthy" and not flagged(o, beta))
    return {"tp": tp, "fp": fp, "fn": fn, "tn": tn}


def rates(c: dict) -> dict:
    tp, fp, fn, tn = c["tp"], c["fp"], c["fn"], c["tn"]
    return {
        "accuracy": _ratio(tp + tn, tp + tn + fp + fn),
        "sensitivity": _ratio(tp, tp + fn),
        "specificity": _ratio(tn, tn + fp),
        "ppv": _ratio(tp, tp + fp),
        "npv": _ratio(tn, tn + fn),
    }


def roc(outcomes: list[CycleOutcome]) -> tuple[list[float], list[float], list[float]]:
    """(fpr, tpr, thresholds), thresholds descending; each point is 'flag the cycle when score >= threshold'."""
    scores = sorted({o.score for o in outcomes}, reverse=True)
    thresholds = [math.inf] + scores + [-math.inf]
    pos = sum(1 for o in outcomes if o.truth != "healthy")
    neg = len(outcomes) - pos
    fpr, tpr = [], []
    for th in thresholds:
        c = confusion(outcomes, th)
        tpr.append(_ratio(c["tp"], pos) if pos else 0.0)
        fpr.append(_ratio(c["fp"], neg) if neg else 0.0)
    return fpr, tpr, thresholds


def auc(fpr: list[float], tpr: list[float]) -> float:
    """Trapezoidal area under the ROC: sum (fpr_k+1 - fpr_k) (tpr_k+1 + tpr_k) / 2."""
    x, y = np.asarray(fpr, float), np.asarray(tpr, float)
    order = np.lexsort((y, x))
    x, y = x[order], y[order]
    return float(np.sum(np.diff(x) * (y[1:] + y[:-1]) / 2.0))


def isolation(outcomes: list[CycleOutcome], beta: float | None, labels: list[str]) -> tuple[float, dict]:
    """Share of detected faulty cycles whose isolated fault is the injected one, and the per-type matrix.

    matrix[true][predicted], predicted in labels + "missed".
    """
    matrix = {t: {p: 0 for p in list(labels) + ["missed"]} for t in labels}
    right = detected = 0
    for o in outcomes:
        if o.truth == "healthy" or o.truth not in matrix:
            continue
        if flagged(o, beta):
            detected += 1
            pred = o.isolated if o.isolated in matrix[o.truth] else "unknown"
            if pred not in matrix[o.truth]:
                matrix[o.truth][pred] = 0
            matrix[o.truth][pred] += 1
            right += int(o.isolated == o.truth)
        else:
            matrix[o.truth]["missed"] += 1
    return _ratio(right, detected), matrix


def delays(outcomes: list[CycleOutcome], field: str = "detected_t") -> dict:
    """Median, p95 and count of (field - onset) over the faulty cycles that have it (detected_t: the
    score's crossing; coded_t: the fault code)."""
    d = [getattr(o, field) - (o.onset_s or 0.0) for o in outcomes
         if o.truth != "healthy" and getattr(o, field) is not None]
    if not d:
        return {"median": float("nan"), "p95": float("nan"), "n": 0}
    a = np.asarray(d, float)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "n": int(len(a))}


def false_alarms_per_hour(outcomes: list[CycleOutcome]) -> float:
    healthy = [o for o in outcomes if o.truth == "healthy"]
    hours = sum(o.hours for o in healthy)
    return _ratio(sum(o.alarms for o in healthy), hours)


def summarise(outcomes: list[CycleOutcome], beta: float | None, labels: list[str],
              paper_betas=(0.90, 0.91, 0.92, 0.93, 0.94, 0.95, 0.96, 0.97, 0.98, 0.99)) -> dict:
    """Every metric of the report for one method.

    beta: the operating point on the score (a posterior threshold); None uses each cycle's own
    decision (`fired`), for baselines whose score is not a probability.
    """
    c = confusion(outcomes, beta)
    fpr, tpr, th = roc(outcomes)
    iso, matrix = isolation(outcomes, beta, labels)
    out = dict(rates(c))
    out["confusion"] = c
    out["auc"] = auc(fpr, tpr)
    out["roc"] = {"fpr": fpr, "tpr": tpr, "thresholds": [None if math.isinf(x) else x for x in th]}
    paper = []
    for b in (paper_betas if beta is not None else ()):
        cb = confusion(outcomes, b)
        r = rates(cb)
        paper.append({"beta": b, "tpr": r["sensitivity"], "fpr": 1.0 - r["specificity"]
                      if not math.isnan(r["specificity"]) else float("nan")})
    out["roc_paper_range"] = paper
    out["isolation_accuracy"] = iso
    out["isolation_confusion"] = matrix
    out["detection_delay_s"] = delays(outcomes)
    out["code_delay_s"] = delays(outcomes, "coded_t")
    out["false_alarms_per_hour"] = false_alarms_per_hour(outcomes)
    return out


def by_group(groups: dict[str, list[CycleOutcome]], beta: float | None, labels: list[str]) -> dict:
    """Per group of faulty cycles (an onset phase): cycles, sensitivity, isolation accuracy and the median
    detection delay."""
    out = {}
    for name, outcomes in groups.items():
        if not outcomes:
            continue
        r = rates(confusion(outcomes, beta))
        iso, _ = isolation(outcomes, beta, labels)
        out[name] = {"cycles": len(outcomes), "sensitivity": r["sensitivity"], "isolation_accuracy": iso,
                     "detection_delay_s_median": delays(outcomes)["median"],
                     "code_delay_s_median": delays(outcomes, "coded_t")["median"]}
    return out
