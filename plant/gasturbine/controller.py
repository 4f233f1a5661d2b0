"""The two-shaft gas turbine's ECU: min-max fuel control (reference §2, paper Eqs. 20-21).

Five transient loops each return a fuel increment every tick; the selection is ::

    F_trans = max(dF_dec, min(dF_acc, dF_NGGmax, dF_NPTmax, dF_NPTrequired))   (Eq. 20)
    F_total = clip(F_total_prev + F_trans, F_min, F_max)                       (Eq. 21)

i.e. the steady-state part F_steady is the fuel held from the last tick: one shared state,
no windup, bumpless switching. The VIGV command follows the schedule over corrected N_GG. An
optional TIT limiter joins the Min (off by default, as in the reference tests). The sampling
time is a setting (53, 75, 102 ms in the paper). Plain Python: it runs every 53-102 ms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from plant.errors import ConfigError
from plant.gasturbine.schedule import vigv_schedule

LOOP_NAMES = ("req", "npt_max", "ngg_max", "acc", "dec", "tit_max")
LOOP_REQ, LOOP_NPTMAX, LOOP_NGGMAX, LOOP_ACC, LOOP_DEC, LOOP_TIT = range(6)


@dataclass(frozen=True)
class GtControllerSettings:
    """Controller settings (reference §2 table; ASSUMED there). Rates in 1/s of design."""

    period_s: float = 0.053
    n_gg_d_rpm: float = 9705.0
    n_pt_d_rpm: float = 7700.0
    kp: float = 40.0
    ki: float = 30.0
    kp_l: float = 15.0
    ki_l: float = 6.0
    k_acc: float = 20.0
    k_dec: float = 20.0
    ndot_acc: float = 0.02
    ndot_dec: float = -0.05
    n_pt_max: float = 1.05
    n_gg_max: float = 1.02
    fuel_min: float = 0.25
    fuel_max: float = 1.75
    tit_max_c: float = math.inf
    k_tit: float = 0.01
    #: speed droop on grid: governor error rrv - n_pt - droop (F - F_reset) / F_design
    droop: float = 0.0
    fuel_design: float = 1.4484

    def __post_init__(self) -> None:
        if not 0.005 <= self.period_s <= 0.5:
            raise ConfigError(
                f"gas-turbine controller sampling time must be 5 .. 500 ms, got "
                f"{self.period_s * 1e3:g} ms",
                key="period_s",
            )
        if not 0.0 < self.fuel_min < self.fuel_max:
            raise ConfigError("gas-turbine controller: need 0 < fuel_min < fuel_max")

    def with_(self, **kw: float) -> GtControllerSettings:
        """A copy with some settings changed."""
        return replace(self, **kw)


#: Calibration labels of the controller -> (setting, factor from the label's unit).
LABELS: dict[str, tuple[str, float]] = {
    "GT_Gov_Kp": ("kp", 1.0),
    "GT_Gov_Ki": ("ki", 1.0),
    "GT_Ctl_Ts": ("period_s", 1e-3),
}


def settings_from_labels(
    values: dict[str, float], base: GtControllerSettings | None = None
) -> GtControllerSettings:
    """Settings with the values of calibration labels (:data:`LABELS`) applied.

    Raises
    ------
    ConfigError
        None of the labels is known (the file is not for this controller).
    """
    kw = {LABELS[k][0]: float(v) * LABELS[k][1] for k, v in values.items() if k in LABELS}
    if not kw:
        raise ConfigError(
            f"calibration has none of the gas-turbine controller labels {', '.join(LABELS)}"
        )
    return (base or GtControllerSettings()).with_(**kw)


class GtController:
    """Min-max fuel controller and VIGV schedule, ticked every ``period_s``."""

    def __init__(self, settings: GtControllerSettings | None = None) -> None:
        self.settings = settings or GtControllerSettings()
        self.fuel_cmd = 0.0
        self.fuel_ref = 0.0
        self.vigv_cmd = 0.0
        self.active_loop = LOOP_REQ
        self.ndot = 0.0
        self._ngg_prev = 1.0
        self._e = {"req": 0.0, "npt": 0.0, "ngg": 0.0}

    def reset(self, fuel: float, n_gg_rpm: float, n_pt_rpm: float, rrv: float = 1.0) -> None:
        """Start bumplessly from a steady state."""
        s = self.settings
        self.fuel_cmd = float(fuel)
        self.fuel_ref = float(fuel)
        ngg, npt = n_gg_rpm / s.n_gg_d_rpm, n_pt_rpm / s.n_pt_d_rpm
        self._ngg_prev = ngg
        self._e = {"req": self._gov_error(rrv, npt), "npt": s.n_pt_max - npt}
        self._e["ngg"] = s.n_gg_max - ngg
        self.vigv_cmd = vigv_schedule(ngg)
        self.ndot = 0.0
        self.active_loop = LOOP_REQ

    def _gov_error(self, rrv: float, npt: float) -> float:
        s = self.settings
        return rrv - npt - s.droop * (self.fuel_cmd - self.fuel_ref) / s.fuel_design

    def tick(
        self,
        n_gg_rpm: float,
        n_pt_rpm: float,
        rrv: float = 1.0,
        t_amb_c: float = 15.0,
        tit_c: float = math.nan,
    ) -> tuple[float, float]:
        """One sampling period: returns (fuel command kg/s, VIGV command deg)."""
        s = self.settings
        ts = s.period_s
        ngg, npt = n_gg_rpm / s.n_gg_d_rpm, n_pt_rpm / s.n_pt_d_rpm
        self.ndot = (ngg - self._ngg_prev) / ts
        e_req = self._gov_error(rrv, npt)
        e_npt = s.n_pt_max - npt
        e_ngg = s.n_gg_max - ngg
        d_req = s.kp * (e_req - self._e["req"]) + s.ki * ts * e_req
        d_npt = s.kp_l * (e_npt - self._e["npt"]) + s.ki_l * ts * e_npt
        d_ngg = s.kp_l * (e_ngg - self._e["ngg"]) + s.ki_l * ts * e_ngg
        d_acc = s.k_acc * ts * (s.ndot_acc - self.ndot)
        d_dec = s.k_dec * ts * (s.ndot_dec - self.ndot)
        cands = [d_req, d_npt, d_ngg, d_acc]
        if math.isfinite(s.tit_max_c) and math.isfinite(tit_c):
            cands.append(s.k_tit * ts * (s.tit_max_c - tit_c))
        low = min(cands)
        trans = max(d_dec, low)
        if d_dec > low:
            self.active_loop = LOOP_DEC
        else:
            order = (LOOP_REQ, LOOP_NPTMAX, LOOP_NGGMAX, LOOP_ACC, LOOP_TIT)
            self.active_loop = order[cands.index(low)]
        self.fuel_cmd = min(max(self.fuel_cmd + trans, s.fuel_min), s.fuel_max)
        th = math.sqrt((t_amb_c + 273.15) / 288.15)
        self.vigv_cmd = vigv_schedule(ngg / th)
        self._ngg_prev = ngg
        self._e = {"req": e_req, "npt": e_npt, "ngg": e_ngg}
        return self.fuel_cmd, self.vigv_cmd
