"""One benchmark figure: a measured value, the baseline measured beside it in the same run, a note."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class Figure:
    name: str
    value: float
    baseline_name: str | None = None
    baseline_value: float | None = None
    note: str = ""
