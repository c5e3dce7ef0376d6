"""Compare a fresh fingerprint with the checked-in one: a readable list of what differs.

Strings, ints, bools and None must be equal; floats within |got - want| <= abs + rel * |want|.
A list of a different length (a decision more or fewer) is shown as a unified diff of its items,
one JSON line each, so an extra or missing health change reads as one added or removed line.
"""

from __future__ import annotations

import difflib
import json

MAX_LINES = 60


def differences(want, got, tol: dict, path: str = "") -> list[str]:
    """Lines naming each difference between `want` (checked in) and `got` (this run)."""
    if isinstance(want, dict) and isinstance(got, dict):
        out = []
        for k in want:
            if k in got:
                out.extend(differences(want[k], got[k], tol, f"{path}.{k}"))
            else:
                out.append(f"{path}.{k}: missing in this run (checked in: {_short(want[k])})")
        out.extend(f"{path}.{k}: new in this run ({_short(got[k])})" for k in got if k not in want)
        return out
    if isinstance(want, list) and isinstance(got, list):
        if len(want) != len(got):
            return _list_diff(want, got, path)
        out = []
        for i, (w, g) in enumerate(zip(want, got)):
            out.extend(differences(w, g, tol, f"{path}[{i}]"))
        return out
    if _is_float(want) and _is_float(got) and not (isinstance(want, int) and isinstance(got, int)):
        if abs(got - want) <= tol["abs"] + tol["rel"] * abs(want):
            return []
        return [f"{path}: checked in {want!r}, this run {got!r} (difference {got - want:.3g})"]
    if type(want) is not type(got) or want != got:
        return [f"{path}: checked in {_short(want)}, this run {_short(got)}"]
    return []


def report(name: str, lines: list[str]) -> str:
    """The message of a failed golden test."""
    shown = lines[:MAX_LINES]
    more = [f"... and {len(lines) - MAX_LINES} more lines"] if len(lines) > MAX_LINES else []
    return "\n".join([f"golden run {name!r} differs from tests/golden/{name}.json:", *shown, *more,
                      "A deliberate change to the diagnosis: `python -m tests.golden --update`, and commit the "
                      "fingerprints with the change, the reason in the commit message."])


def _list_diff(want: list, got: list, path: str) -> list[str]:
    a = [json.dumps(x, sort_keys=True) for x in want]
    b = [json.dumps(x, sort_keys=True) for x in got]
    head = f"{path}: {len(want)} items checked in, {len(got)} in this run (- checked in, + this run):"
    body = [ln for ln in difflib.unified_diff(a, b, lineterm="", n=1)][2:]
    return [head, *("    " + ln for ln in body)]


def _is_float(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _short(v) -> str:
    text = json.dumps(v, sort_keys=True)
    return text if len(text) <= 120 else text[:117] + "..."
