"""The turbojet's ECU: min-max fuel control (reference §2, paper Eq. 9).

Four loops propose a fuel flow each ECU tick (T_s = 56 ms); the selection is ::

    fuel = min(min(max(fuel_dec, fuel_pla), fuel_nmax), fuel_acc)

All loops are in velocity (incremental) form on one shared state, the last command, so an
unselected loop cannot wind up and switching is bumpless. Sensors are sampled at the tick and
the command is held until the next one (ZOH). Plain Python: it runs every 56 ms.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from plant.errors import ConfigError

LOOP_NAMES = ("pla", "nmax", "acc", "dec")
LOOP_PLA, LOOP_NMAX, LOOP_ACC, LOOP_DEC = range(4)


@dataclass(frozen=True)
class TurbojetEcuSettings:
    """Controller settings (reference §2 table; all ASSUMED there)."""

    period_s: float = 0.056
    n_design_rpm: float = 30000.0
    pla_max_deg: float = 70.0
    cpr_idle: float = 1.6
    cpr_max: float = 4.0
    kp_pla: float = 0.06
    ki_pla: float = 0.15
    n_max: float = 1.00
    kp_n: float = 0.30
    ki_n: float = 1.0
    acc_n: tuple[float, ...] = (0.5, 0.7, 0.9, 1.05)
    acc_ndot: tuple[float, ...] = (0.06, 0.12, 0.12, 0.08)
    ndot_dec: float = -0.15
    k_acc: float = 1.0
    k_dec: float = 1.0
    fuel_min: float = 0.015
    fuel_max: float = 0.16
    extra: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        if not 0.001 <= self.period_s <= 1.0:
            raise ConfigError(
                f"turbojet ECU period must be 1 .. 1000 ms, got {self.period_s * 1e3:g} ms",
                key="period_s",
            )
        if len(self.acc_n) != len(self.acc_ndot) or list(self.acc_n) != sorted(self.acc_n):
            raise ConfigError("acceleration schedule: acc_n must rise and match acc_ndot")
        if not 0.0 < self.fuel_min < self.fuel_max:
            raise ConfigError("turbojet ECU: need 0 < fuel_min < fuel_max", key="fuel_min")

    def with_(self, **kw: float) -> TurbojetEcuSettings:
        """A copy with some settings changed."""
        return replace(self, **kw)


class TurbojetEcu:
    """Min-max fuel controller, ticked every :attr:`TurbojetEcuSettings.period_s`."""

    def __init__(self, settings: TurbojetEcuSettings | None = None) -> None:
        self.settings = settings or TurbojetEcuSettings()
        self.fuel_cmd = 0.0
        self.active_loop = LOOP_PLA
        self.cpr_dem = self.settings.cpr_idle
        self.proposals = np.zeros(4)
        self._n_prev = 0.0
        self._e_prev = 0.0
        self._eps_prev = 0.0
        self.ndot = 0.0

    def reset(self, fuel_cmd: float, n_rpm: float, cpr: float, pla_deg: float) -> None:
        """Start bumplessly from a steady state."""
        s = self.settings
        self.fuel_cmd = float(fuel_cmd)
        self._n_prev = n_rpm / s.n_design_rpm
        self.cpr_dem = self.demand(pla_deg)
        self._e_prev = self.cpr_dem - cpr
        self._eps_prev = s.n_max - self._n_prev
        self.ndot = 0.0
        self.active_loop = LOOP_PLA

    def demand(self, pla_deg: float) -> float:
        """CPR demand of the power lever."""
        s = self.settings
        frac = min(max(pla_deg / s.pla_max_deg, 0.0), 1.0)
        return s.cpr_idle + (s.cpr_max - s.cpr_idle) * frac

    def tick(self, n_rpm: float, cpr: float, pla_deg: float) -> float:
        """One ECU period: sample, run the four loops, select (Eq. 9); returns the command."""
        s = self.settings
        ts = s.period_s
        n = n_rpm / s.n_design_rpm
        self.ndot = (n - self._n_prev) / ts
        self.cpr_dem = self.demand(pla_deg)
        e = self.cpr_dem - cpr
        eps = s.n_max - n
        last = self.fuel_cmd
        f_pla = last + s.kp_pla * (e - self._e_prev) + s.ki_pla * ts * e
        f_n = last + s.kp_n * (eps - self._eps_prev) + s.ki_n * ts * eps
        ndot_acc = float(np.interp(n, s.acc_n, s.acc_ndot))
        f_acc = last + s.k_acc * ts * (ndot_acc - self.ndot)
        f_dec = last + s.k_dec * ts * (s.ndot_dec - self.ndot)
        sel = min(min(max(f_dec, f_pla), f_n), f_acc)
        self.proposals[:] = (f_pla, f_n, f_acc, f_dec)
        # the loop that won: the first whose proposal is the selected value, in Eq. 9's order
        if sel == f_acc:
            self.active_loop = LOOP_ACC
        elif sel == f_n:
            self.active_loop = LOOP_NMAX
        elif sel == f_dec and f_dec > f_pla:
            self.active_loop = LOOP_DEC
        else:
            self.active_loop = LOOP_PLA
        self.fuel_cmd = min(max(sel, s.fuel_min), s.fuel_max)
        self._n_prev, self._e_prev, self._eps_prev = n, e, eps
        return self.fuel_cmd
