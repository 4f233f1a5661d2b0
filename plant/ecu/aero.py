"""The aviation diesel's test ECU: idle-speed PID, pilot hand-over, fuel limiting, shutdown.

A 100 Hz task (:func:`ecu_tick`, numba) inside the aviation diesel's loop, after
``shared/reference/aero_diesel_000.md`` section 2.9 (Kučera et al.: discrete PID at 0.01 s,
rack saturation, anti-windup with tracking, active above 150 rpm):

* ``engine_on`` = 0 (or the plant's safe state): rack 0, integrator and derivative cleared,
  the enable latch released (mode OFF) - the shutdown;
* cranking: the rack stays at 0 until the speed first exceeds ``enable_rpm`` (mode CRANK);
  the latch then holds for the rest of the run;
* from then on, every tick: the PID on ``idle_rpm - n`` (derivative on the measurement,
  first-order filtered with ``tf_s``), its output ``u_pid`` clipped to ``[0, rack_max(n)]``,
  and the pilot's lever ``fuel_cmd_pct`` through a maximum selector:
  ``u = clip(max(u_pid, u_pilot), 0, rack_max(n))``. The integrator is updated by
  back-calculation ``I += Ki e Ts + (Ts/Tt)(u - v)``, which is the anti-windup (while the
  rack saturates) and the tracking (while the pilot's value wins, ``u_pid`` is held just
  below it), so both the start (saturated rack on the way up from cranking) and the
  hand-back from the pilot to the idle governor are bumpless (mode IDLE_PID / PILOT);
* fuel limiting: ``rack_max(n)``, a curve over speed (default: 100 % up to 2350 rpm, cut
  linearly to 0 at 2600 rpm: an overspeed fuel limiter that the governed propeller never
  reaches, but a runaway with a failed governor does).

The state lives in a ``float64`` array (indices ``E_*``), the calibration in another
(``C_*``) plus the packed ``rack_max`` curve.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields

import numpy as np
from numba import njit

from plant.errors import ConfigError
from plant.models.aero.tables import Table, lookup
from plant.models.aero.tables import pack as pack_tables

# --- modes ----------------------------------------------------------------------------------
MODE_OFF, MODE_CRANK, MODE_IDLE_PID, MODE_PILOT = 0, 1, 2, 3
MODE_NAMES = ("OFF", "CRANK", "IDLE_PID", "PILOT")

# --- state ----------------------------------------------------------------------------------
E_I, E_D, E_NPREV, E_ENABLED, E_RACK, E_MODE, E_PID, E_NEXT_T, E_LIMIT = range(9)
N_E = 9

# --- calibration ----------------------------------------------------------------------------
C_IDLE, C_ENABLE, C_KP, C_KI, C_KD, C_TF, C_TT, C_TS = range(8)
N_C = 8

#: Calibration label names of the scalars (the DoE example exports these), in ``C_*`` order.
LABELS = (
    "AeroIdle_Set",
    "AeroIdle_EnableSpd",
    "AeroIdle_Kp",
    "AeroIdle_Ki",
    "AeroIdle_Kd",
    "AeroIdle_Tf",
    "AeroIdle_Tt",
    "AeroEcu_Period",
)

#: Physical limits of each label (as an A2L's LOWER/UPPER LIMIT would give them; ASSUMED: wide
#: enough for any sensible idle governor of this engine, narrow enough to catch a slip of a
#: unit or an exponent). A calibration outside them is refused on load.
LABEL_LIMITS: dict[str, tuple[float, float]] = {
    "AeroIdle_Set": (400.0, 1500.0),
    "AeroIdle_EnableSpd": (50.0, 600.0),
    "AeroIdle_Kp": (0.0, 10.0),
    "AeroIdle_Ki": (0.0, 50.0),
    "AeroIdle_Kd": (0.0, 1.0),
    "AeroIdle_Tf": (1e-4, 1.0),
    "AeroIdle_Tt": (1e-3, 10.0),
    "AeroEcu_Period": (1e-3, 0.1),
}


def default_rack_max() -> Table:
    """Fuel limiter curve ``rack_max_pct(n)``: full rack to 2350 rpm, 0 at 2600 rpm."""
    return Table("rack_max_pct", [0.0, 2350.0, 2600.0], None, [100.0, 100.0, 0.0], 0.0, 100.0)


@dataclass(frozen=True)
class AeroEcuParams:
    """Calibration of the test ECU (gains in rack percent per rpm).

    Attributes
    ----------
    idle_rpm : float
        Idle speed set-point.
    enable_rpm : float
        Speed above which the controller starts acting (latched).
    kp, ki, kd : float
        PID gains: %/rpm, %/(rpm s), % s/rpm.
    tf_s : float
        Derivative filter time constant.
    tt_s : float
        Back-calculation (tracking) time constant.
    period_s : float
        Task period (10 ms).
    rack_max : Table
        Fuel limiter curve over speed (rpm -> %).
    """

    idle_rpm: float = 800.0
    enable_rpm: float = 150.0
    kp: float = 0.30
    ki: float = 0.50
    kd: float = 0.015
    tf_s: float = 0.02
    tt_s: float = 0.10
    period_s: float = 0.01
    rack_max: Table = field(default_factory=default_rack_max)

    def __post_init__(self) -> None:
        problems = []
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "rack_max":
                continue
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
                problems.append(f"{f.name}={v!r}: must be a finite number")
            elif v < 0:
                problems.append(f"{f.name}={v!r}: must not be negative")
        if not problems:
            if self.tt_s <= 0 or self.period_s <= 0:
                problems.append("tt_s and period_s must be positive")
            if self.idle_rpm <= self.enable_rpm:
                problems.append("idle_rpm must be above enable_rpm")
        if problems:
            raise ConfigError(
                f"aero-diesel ECU calibration: {'; '.join(problems)}",
                problems=problems,
                key="ecu",
            )

    def labels(self) -> dict[str, float]:
        """The scalars as calibration labels (:data:`LABELS`)."""
        return dict(zip(LABELS, pack(self)[0].tolist(), strict=True))

    def with_labels(self, values: Mapping[str, float]) -> AeroEcuParams:
        """A copy with the scalars named by calibration labels (:data:`LABELS`) replaced.

        Raises
        ------
        ConfigError
            A label that is not one of :data:`LABELS`, or a bad value.
        """
        unknown = sorted(set(values) - set(LABELS))
        if unknown:
            raise ConfigError(
                f"aero-diesel ECU: unknown label(s) {', '.join(unknown)}; valid: "
                f"{', '.join(LABELS)}",
                key=unknown[0],
            )
        for k, v in values.items():
            lo, hi = LABEL_LIMITS[k]
            if not (isinstance(v, int | float) and math.isfinite(v) and lo <= v <= hi):
                raise ConfigError(
                    f"aero-diesel ECU: label {k!r}: {v!r} is outside its limits {lo:g}..{hi:g}",
                    key=k,
                )
        fields_ = ("idle_rpm", "enable_rpm", "kp", "ki", "kd", "tf_s", "tt_s", "period_s")
        by_label = dict(zip(LABELS, fields_, strict=True))
        return dataclasses.replace(self, **{by_label[k]: float(v) for k, v in values.items()})


def pack(cal: AeroEcuParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(c, flat, index)``: the scalar vector and the packed fuel limiter curve."""
    c = np.array(
        [cal.idle_rpm, cal.enable_rpm, cal.kp, cal.ki, cal.kd, cal.tf_s, cal.tt_s, cal.period_s],
        dtype=float,
    )
    flat, index = pack_tables([cal.rack_max])
    return c, flat, index


def new_state() -> np.ndarray:
    """ECU state after power-up (OFF, first task at t = 0)."""
    return np.zeros(N_E)


@njit(cache=True)
def ecu_tick(
    es: np.ndarray,
    c: np.ndarray,
    flat: np.ndarray,
    index: np.ndarray,
    engine_on: bool,
    pilot_pct: float,
    n: float,
) -> float:
    """One 10 ms task on the measured speed ``n`` (rpm); returns the rack (%) to hold."""
    ts = c[C_TS]
    if not engine_on:
        es[E_RACK] = 0.0
        es[E_I] = 0.0
        es[E_D] = 0.0
        es[E_ENABLED] = 0.0
        es[E_MODE] = MODE_OFF
        es[E_PID] = 0.0
        es[E_LIMIT] = 0.0
    else:
        if n > c[C_ENABLE]:
            es[E_ENABLED] = 1.0
        if es[E_ENABLED] < 0.5:
            es[E_RACK] = 0.0
            es[E_MODE] = MODE_CRANK
            es[E_PID] = 0.0
        else:
            err = c[C_IDLE] - n
            # derivative on the measurement, first-order filter
            es[E_D] += ts / (c[C_TF] + ts) * (-c[C_KD] * (n - es[E_NPREV]) / ts - es[E_D])
            v = c[C_KP] * err + es[E_I] + es[E_D]
            hi = lookup(flat, index, 0, n, 0.0)
            u_pid = min(max(v, 0.0), hi)
            u_pil = min(max(pilot_pct, 0.0), 100.0)
            u = min(max(max(u_pid, u_pil), 0.0), hi)
            # back-calculation: anti-windup while saturated, tracking while the pilot wins
            es[E_I] += c[C_KI] * err * ts + (ts / c[C_TT]) * (u - v)
            es[E_RACK] = u
            es[E_PID] = u_pid
            es[E_MODE] = MODE_IDLE_PID if u_pid >= u_pil else MODE_PILOT
            es[E_LIMIT] = 1.0 if max(v, u_pil) > hi else 0.0
    es[E_NPREV] = n
    return es[E_RACK]
