"""Optional plant subsystems an APU type may have (switched on by its type file; apu131 has none).

- IgvLoadCompressor ([load_compressor] table): a load compressor whose inlet guide vanes (IGV) the
  ECU schedules on the bleed demand and the inlet temperature; the bleed's shaft torque follows the
  vanes' position, which slews at a finite rate.
- the oil pressure regulator ([oil] regulated_pressure_kpa): see regulated_oil_pressure.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

ISA_T_K = 288.15


@dataclass
class IgvLoadCompressor:
    """Bleed demand -> IGV position -> the load compressor's share of its full-bleed torque.

    ECU schedule (position command, fraction of full open):

        igv_cmd = clip(igv_min + (1 - igv_min) * (bleed / 100) * theta^k_T,  igv_min, 1)

    (theta = T_in / 288.15: hot air is thinner, so the vanes open further for the same bleed mass
    flow; the closed stop igv_min is never fully shut). The actuator slews towards the command at
    most rate_per_s (fraction of travel per second). The shaft torque the load compressor absorbs is

        T_bleed = T_b100 * igv^e * n^2 * delta / sqrt(theta)

    so a closed-IGV load compressor still costs igv_min^e of its full-bleed torque, a bleed step
    reaches the shaft over (igv_cmd - igv) / rate seconds, and on a hot day the same demand costs
    more. At full bleed and ISA igv = 1: T_bleed is the type's bleed_torque_100_nm, as without IGVs.
    """

    igv_min: float
    temp_exponent: float
    rate_per_s: float
    torque_exponent: float
    theta: float = 1.0

    @classmethod
    def from_type(cls, unit: dict[str, Any], inlet_temp_k: float) -> "IgvLoadCompressor | None":
        lc = unit.get("load_compressor")
        if not lc:
            return None
        return cls(float(lc["igv_min_open"]), float(lc["igv_temp_exponent"]), float(lc["igv_rate_per_s"]),
                   float(lc["igv_torque_exponent"]), inlet_temp_k / ISA_T_K)

    def command(self, bleed_pct: float) -> float:
        """The ECU's IGV position command for a bleed demand (%), fraction of full open."""
        x = self.igv_min + (1.0 - self.igv_min) * (bleed_pct / 100.0) * self.theta ** self.temp_exponent
        return min(1.0, max(self.igv_min, x))

    def slew(self, igv: float, bleed_pct: float, dt: float) -> float:
        """The vanes' position after dt s moving towards command(bleed_pct) at the slew rate."""
        target = self.command(bleed_pct)
        step = self.rate_per_s * dt
        return target if abs(target - igv) <= step else igv + (step if target > igv else -step)

    def torque_fraction(self, igv: float) -> float:
        """T_bleed / (T_b100 * n^2 * delta / sqrt(theta)) at this IGV position: igv^e."""
        return igv ** self.torque_exponent


def regulated_oil_pressure(p_pump: float, p_reg: float | None) -> float:
    """Oil pressure after a pressure-regulating valve: the pump's pressure up to the regulated value,
    then flat (the valve spills the excess), min(p_pump, p_reg); no regulator (None): p_pump."""
    if p_reg is None or p_pump < p_reg:
        return p_pump
    return p_reg
