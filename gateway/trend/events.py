"""In-run forecast events: the /apu/forecast records a timeline shows, as plain records.

The trend monitor publishes a forecast of every active fault at most every period_s; a timeline shows
the first one of each fault that is not settling, then one whenever the verdict changes (growing <->
not growing) or the time to limit moves by more than 20 % from the last one shown. ForecastEvent holds
that record's numbers; `text()` formats them (replay's timeline prints it beside the record's time).
"""

from __future__ import annotations

from dataclasses import dataclass

UNITS = {"egt_offset": "K", "oil_offset": "kPa", "vib_excess": "mm/s", "fuel_metering": ""}
CHANGE = 0.2      # a new event when the time to limit moves by more than this fraction


@dataclass(frozen=True)
class ForecastEvent:
    t: float                            # s, time of the forecast (frame time)
    fault: str
    parameter: str                      # the health parameter (gateway.estimation.model.HEALTH_NAMES)
    status: str                         # "growing", "steady" or "at_limit"
    magnitude: float                    # parameter - its pre-fault level
    limit: float
    growth_rate_per_s: float | None = None
    growth_rate_std: float | None = None
    time_to_limit_s: float | None = None
    time_to_limit_lo_s: float | None = None
    time_to_limit_hi_s: float | None = None     # None: open (the rate's interval reaches 0)
    level: float = 0.9

    @classmethod
    def from_record(cls, rec: dict) -> "ForecastEvent":
        """From an /apu/forecast record (gateway.trend.schemas.forecast)."""
        return cls(**{k: rec.get(k) for k in cls.__dataclass_fields__ if k in rec})

    @property
    def unit(self) -> str:
        return UNITS.get(self.parameter, "")

    def text(self) -> str:
        u = self.unit
        head = f"forecast {self.fault}: {self.parameter} {self.magnitude:+.3g} {u} from its pre-fault level"
        if self.status == "at_limit":
            return head + f", at its limit {self.limit:.3g} {u}"
        if self.time_to_limit_s is None:
            return head + f", not growing ({self.growth_rate_per_s:+.2g} +- {self.growth_rate_std:.2g} {u}/s)"
        hi = "open" if self.time_to_limit_hi_s is None else f"{self.time_to_limit_hi_s:.0f}"
        return (head + f", growing {self.growth_rate_per_s:+.2g} +- {self.growth_rate_std:.2g} {u}/s: limit in "
                f"{self.time_to_limit_s:.0f} s ({self.time_to_limit_lo_s:.0f}-{hi} s, {self.level:.0%})")


def is_news(event: ForecastEvent, last: ForecastEvent | None) -> bool:
    """Whether a timeline shows `event` after `last` (the fault's previous event shown, None: none yet)."""
    if event.status == "settling":
        return False
    if last is None:
        return True
    ttl, before = event.time_to_limit_s, last.time_to_limit_s
    if (ttl is None) != (before is None):
        return True
    return ttl is not None and abs(ttl - before) > CHANGE * max(before, 1e-9)
