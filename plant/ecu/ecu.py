"""The plant's engine control unit: torque structure, limiters, idle control, overrides.

The ECU runs as a 100 Hz task inside the executive's numba loop (:func:`ecu_tick`). Its
calibration is an :class:`~plant.ecu.labels.EcuCalibration` (labels of
:mod:`plant.ecu.labels`), packed by :func:`pack` into flat arrays for numba.

Signal flow of one task
-----------------------
1. Torque demand: the bench's torque demand (Nm), or ``PedalToTrq_KF(n, pedal)`` from the
   accelerator pedal (bench or driver model).
2. Speed governor: the demand is cut linearly from ``SpdLim_Max`` to the drag torque
   (zero fuel) at ``SpdLim_Max + SpdLim_Droop``.
3. Idle speed PID on ``IdleSpd_Set - n`` (derivative on the measured speed, filtered),
   active below ``IdleSpd_Set + IdleSpd_Band``; its output ``[-IdleTrq_Max, IdleTrq_Max]``
   is combined with the demand by a maximum selector. Anti-windup: the integrator is
   clamped to ``[-IdleTrq_Max, IdleTrq_Max]`` and frozen while the output is saturated in
   the error's direction or the driver's demand is the larger one. Tracking (bumpless
   transfer): while inactive, the integrator follows ``min(demand, 0) - P - D`` so the
   PID takes over without a step (under the maximum selector an output below the demand
   has no effect; tracking only the non-positive part keeps the integrator from holding a
   driver's high demand).
4. Torque to fuel: ``TrqToFuel_KF(n, T)``, extended linearly below its first torque
   breakpoint down to zero fuel; the released pedal demands that drag torque (overrun
   fuel cut-off).
5. Limiters: full load ``FuelMax_KL(n)`` and the smoke limiter
   ``W_air * 120 / (n * n_cyl) / (SmokeLim_Lambda * AFR_s)`` from the measured (compressor)
   air mass flow (while it limits, the EGR valve is closed - fully at 10 % excess demand -
   so the turbocharger can build boost: air priority); cranking fuel ``Start_Fuel`` while
   the starter turns the engine; no injection below ``Start_SpdMin`` unless cranking (a
   stalled engine stays stopped).
6. Air path and injection set-points: ``SOI_Main_KF``, ``RailP_Set_KF``, ``EGR_Pos_KF``,
   ``VGT_Pos_KF`` over ``(n, T)``.
7. Calibration overrides: any factor (``fuel_mg``, ``soi_deg``, ``rail_bar``, ``egr_pct``,
   ``vgt_pct``) may be set directly, as a calibration tool would; an overridden fuel bypasses
   the torque structure and the limiters (but not the actuator range). Clearing an override
   returns that factor to the maps.
8. Safe state: the fuel is multiplied by a factor ramped from 1 to 0.
"""

from __future__ import annotations

import functools
import logging
import math
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from plant.ecu.labels import Curve, EcuCalibration, Map
from plant.errors import UnknownNameError

if TYPE_CHECKING:  # pragma: no cover
    from plant.ecu.caldata import CalibrationData

log = logging.getLogger(__name__)

RPM = math.pi / 30.0

# --- packed label table: order of maps/curves in the flat array --------------------------------
L_SOI, L_RAIL, L_EGR, L_VGT, L_FUEL, L_PEDAL, L_FMAX = range(7)
TABLE_LABELS: tuple[str, ...] = (
    "SOI_Main_KF",
    "RailP_Set_KF",
    "EGR_Pos_KF",
    "VGT_Pos_KF",
    "TrqToFuel_KF",
    "PedalToTrq_KF",
    "FuelMax_KL",
)

# --- packed scalars ---------------------------------------------------------------------------
(
    C_LAMBDA_MIN,
    C_IDLE_SET,
    C_KP,
    C_KI,
    C_KD,
    C_IDLE_TMAX,
    C_IDLE_BAND,
    C_SPDLIM,
    C_DROOP,
    C_START_FUEL,
    C_START_NMIN,
    C_START_NOFF,
    C_NCYL,
    C_AFS,
    C_Y_WC,
) = range(15)
C_LO = 15  # 5 actuator lower limits (fuel, soi, rail, egr, vgt)
C_HI = C_LO + 5  # 5 upper limits
C_START_TMAX = C_HI + 5  # s: starter gives up after this long
N_C = C_START_TMAX + 1
SCALAR_LABELS: tuple[str, ...] = (
    "SmokeLim_Lambda",
    "IdleSpd_Set",
    "IdleSpd_Kp",
    "IdleSpd_Ki",
    "IdleSpd_Kd",
    "IdleTrq_Max",
    "IdleSpd_Band",
    "SpdLim_Max",
    "SpdLim_Droop",
    "Start_Fuel",
    "Start_SpdMin",
    "Start_SpdOff",
)

# --- ECU state vector -----------------------------------------------------------------------
(
    E_I,
    E_NPREV,
    E_DNDT,
    E_TDRV,
    E_TDEM,
    E_TIDLE,
    E_ACTIVE,
    E_LIMIT,
    E_SAFE_K,
    E_START_T,
    E_FMAX_FL,
    E_FMAX_SMOKE,
    E_CRANK,
    E_FUEL_MAP,
) = range(14)
N_E = 14
#: limiter flags in E_LIMIT
LIM_NONE, LIM_FULL_LOAD, LIM_SMOKE, LIM_GOVERNOR = 0, 1, 2, 3

# --- ECU inputs (part of the executive's input vector; indices shared with it) ----------------
(I_SRC, I_TDEM, I_PEDAL, I_SAFE, I_SAFE_RAMP, I_START_REQ) = range(6)
I_OVR_ON = 6  # 5 flags
I_OVR_VAL = 11  # 5 values
N_I_ECU = 16
SRC_TORQUE, SRC_PEDAL, SRC_DRIVER = 0, 1, 2

FACTOR_ORDER: tuple[str, ...] = ("fuel_mg", "soi_deg", "rail_bar", "egr_pct", "vgt_pct")
DNDT_TAU = 0.05  # s, filter of the measured speed derivative (D term)


# ==================================================================================================
# Baseline calibration
# ==================================================================================================
def _pedal_map(fuel_map: Map, full_load_torque: np.ndarray) -> Map:
    """Torque demand over speed and pedal.

    Pedal 0 demands the drag torque (the torque at which the torque-to-fuel map, extended
    linearly below its first breakpoint, reaches zero fuel), so a released pedal cuts the fuel
    (overrun); 100 % demands the full-load torque; linear in between.
    """
    speeds = np.asarray(fuel_map.x, dtype=float)
    tfl = np.maximum(np.asarray(full_load_torque, dtype=float), 1.0)
    t0, t1 = fuel_map.y[0], fuel_map.y[1]
    drag = np.empty(speeds.size)
    for k, n in enumerate(speeds):
        f0, f1 = fuel_map(n, t0), fuel_map(n, t1)
        drag[k] = min(t0 - f0 * (t1 - t0) / (f1 - f0), 0.0) if f1 > f0 else min(t0, 0.0)
    drag -= 1.0  # a little margin: zero fuel at zero pedal
    pedal = np.array([0.0, 5.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0, 100.0])
    frac = pedal[:, None] / 100.0
    z = drag[None, :] + frac * (tfl - drag)[None, :]
    return Map(speeds, pedal, z, name="PedalToTrq_KF")


@functools.lru_cache(maxsize=8)
def _baseline_cached(model: str) -> EcuCalibration:
    from plant.ecu import baseline as bl
    from plant.models import engine as eng

    p = eng.preset(model)  # UnknownNameError for a bad name
    pi = eng.PARAM_INDEX
    tables = bl.baseline_tables(model)
    x = np.asarray(tables.speed_rpm, dtype=float)
    y = np.asarray(tables.torque_nm, dtype=float)

    def m(name: str, values: object) -> Map:
        # baseline tables are rows per speed; ECU maps are rows per torque (caldata layout)
        return Map(x, y, np.asarray(values, dtype=float).T, name=name)

    fuel_map = m("TrqToFuel_KF", tables.fuel_mg)
    fmax = Curve(x, np.asarray(tables.full_load_fuel_mg, dtype=float), name="FuelMax_KL")
    idle = float(tables.idle_rpm)
    je = float(p[pi["j_e"]])
    t_peak = float(np.max(tables.full_load_torque_nm))
    n_max = float(p[pi["n_max"]])
    # idle PID: gains scale with the crank inertia (same closed-loop bandwidth for every
    # preset: P pole ~ 8.6 rad/s, integral zero at 2 rad/s)
    kp = je * 0.9  # Nm/rpm
    ki = je * 1.8  # Nm/(rpm s)
    kd = je * 0.012  # Nm s/rpm
    tmax = 0.25 * t_peak
    band = min(0.9 * tmax / kp, 0.25 * idle)
    return EcuCalibration(
        SOI_Main_KF=m("SOI_Main_KF", tables.soi_deg),
        RailP_Set_KF=m("RailP_Set_KF", tables.rail_bar),
        EGR_Pos_KF=m("EGR_Pos_KF", tables.egr_pct),
        VGT_Pos_KF=m("VGT_Pos_KF", tables.vgt_pct),
        TrqToFuel_KF=fuel_map,
        PedalToTrq_KF=_pedal_map(fuel_map, tables.full_load_torque_nm),
        FuelMax_KL=fmax,
        SmokeLim_Lambda=float(tables.lambda_min),
        IdleSpd_Set=idle,
        IdleSpd_Kp=kp,
        IdleSpd_Ki=ki,
        IdleSpd_Kd=kd,
        IdleTrq_Max=tmax,
        IdleSpd_Band=band,
        SpdLim_Max=n_max - 300.0,
        SpdLim_Droop=250.0,
        Start_Fuel=float(np.interp(idle, fmax.x, fmax.z)) * 0.5,
        Start_SpdMin=0.2 * idle,
        Start_SpdOff=0.55 * idle,
        model=model,
    )


def baseline_calibration(model: str = "pc-2.0") -> EcuCalibration:
    """The shipped baseline calibration of preset ``model``.

    The maps are :func:`plant.ecu.baseline.baseline_tables`; the pedal map is the full-load
    torque (from the torque-to-fuel map at the full-load fuel) times the pedal fraction; the
    idle PID gains scale with the crankshaft inertia.

    Raises
    ------
    UnknownNameError
        For an unknown preset (lists the valid ones).
    """
    from plant.models.engine import PRESET_NAMES

    if model not in PRESET_NAMES:
        raise UnknownNameError("engine model preset", model, PRESET_NAMES)
    return _baseline_cached(model)


def baseline_caldata(model: str = "pc-2.0") -> CalibrationData:
    """The shipped baseline calibration of ``model`` as
    :class:`~plant.ecu.caldata.CalibrationData` (every ECU label, with units and functions),
    e.g. to export it with :func:`plant.ecu.formats.dump_file`."""
    from plant.ecu.labels import to_caldata

    return to_caldata(baseline_calibration(model))


# ==================================================================================================
# Packing for numba
# ==================================================================================================
def actuator_limits(p: np.ndarray) -> dict[str, tuple[float, float]]:
    """Actuator limits of engine parameter vector ``p``: factor -> (low, high)."""
    from plant.models.engine import PARAM_INDEX

    pi = PARAM_INDEX

    fmax = p[pi["fmax_q"] : pi["fmax_q"] + 10]
    return {
        "fuel_mg": (0.0, float(np.nanmax(fmax)) * 1.1),
        "soi_deg": (float(p[pi["soi_min"]]), float(p[pi["soi_max"]])),
        "rail_bar": (float(p[pi["rail_min"]]), float(p[pi["rail_max"]])),
        "egr_pct": (0.0, 100.0),
        "vgt_pct": (float(p[pi["vgt_min"]]), float(p[pi["vgt_max"]])),
    }


def pack(cal: EcuCalibration, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pack a calibration into ``(flat, index, scalars)`` arrays for :func:`ecu_tick`.

    ``index[k] = (offset, nx, ny)`` of table ``k`` (``L_*``) in ``flat``, laid out as
    ``x[nx], y[ny], z[ny * nx]`` (row per y); curves have ``ny = 0``.
    """
    from plant.models.engine import PARAM_INDEX

    pi = PARAM_INDEX
    from plant.models.engine import Y_INDEX

    parts: list[np.ndarray] = []
    index = np.zeros((len(TABLE_LABELS), 3), dtype=np.int64)
    off = 0
    for k, name in enumerate(TABLE_LABELS):
        t = getattr(cal, name)
        if isinstance(t, Map):
            chunk = np.concatenate([t.x, t.y, t.z.ravel()])
            index[k] = (off, t.x.size, t.y.size)
        else:
            chunk = np.concatenate([t.x, t.z])
            index[k] = (off, t.x.size, 0)
        parts.append(chunk)
        off += chunk.size
    flat = np.ascontiguousarray(np.concatenate(parts), dtype=np.float64)
    sc = np.zeros(N_C)
    for k, name in enumerate(SCALAR_LABELS):
        sc[k] = float(getattr(cal, name))
    sc[C_NCYL] = p[pi["n_cyl"]]
    sc[C_AFS] = p[pi["afs"]]
    sc[C_Y_WC] = Y_INDEX["w_c_kg_s"]
    lim = actuator_limits(p)
    for k, f in enumerate(FACTOR_ORDER):
        sc[C_LO + k], sc[C_HI + k] = lim[f]
    sc[C_START_TMAX] = 5.0
    return flat, index, sc


# ==================================================================================================
# numba task
# ==================================================================================================
@njit(cache=True)
def _seg(axis_off: int, n: int, flat: np.ndarray, v: float) -> tuple[int, float]:
    """Segment index and fraction of ``v`` on an axis stored at ``flat[axis_off:]``."""
    if v <= flat[axis_off]:
        return 0, 0.0
    if v >= flat[axis_off + n - 1]:
        return n - 2, 1.0
    i = 0
    while i < n - 2 and flat[axis_off + i + 1] < v:
        i += 1
    a = flat[axis_off + i]
    b = flat[axis_off + i + 1]
    return i, (v - a) / (b - a)


@njit(cache=True)
def lookup2(flat: np.ndarray, index: np.ndarray, k: int, x: float, y: float) -> float:
    """Bilinear lookup of packed map ``k`` at ``(x, y)``, clamped to the axes."""
    off = index[k, 0]
    nx = index[k, 1]
    ny = index[k, 2]
    i, tx = _seg(off, nx, flat, x)
    j, ty = _seg(off + nx, ny, flat, y)
    z = off + nx + ny
    z00 = flat[z + j * nx + i]
    z01 = flat[z + j * nx + i + 1]
    z10 = flat[z + (j + 1) * nx + i]
    z11 = flat[z + (j + 1) * nx + i + 1]
    return (1.0 - ty) * ((1.0 - tx) * z00 + tx * z01) + ty * ((1.0 - tx) * z10 + tx * z11)


@njit(cache=True)
def lookup1(flat: np.ndarray, index: np.ndarray, k: int, x: float) -> float:
    """Linear lookup of packed curve ``k`` at ``x``, clamped to the axis."""
    off = index[k, 0]
    nx = index[k, 1]
    i, tx = _seg(off, nx, flat, x)
    z = off + nx
    return (1.0 - tx) * flat[z + i] + tx * flat[z + i + 1]


@njit(cache=True)
def pedal_for_torque(flat: np.ndarray, index: np.ndarray, n: float, torque: float) -> float:
    """Invert ``PedalToTrq_KF`` at speed ``n``: the pedal (%) that demands ``torque``."""
    off = index[L_PEDAL, 0]
    nx = index[L_PEDAL, 1]
    ny = index[L_PEDAL, 2]
    prev_t = lookup2(flat, index, L_PEDAL, n, flat[off + nx])
    if torque <= prev_t:
        return flat[off + nx]
    for j in range(1, ny):
        pj = flat[off + nx + j]
        tj = lookup2(flat, index, L_PEDAL, n, pj)
        if torque <= tj:
            pprev = flat[off + nx + j - 1]
            if tj - prev_t <= 1e-9:
                return pj
            return pprev + (pj - pprev) * (torque - prev_t) / (tj - prev_t)
        prev_t = tj
    return flat[off + nx + ny - 1]


@njit(cache=True)
def fuel_for_torque(flat: np.ndarray, index: np.ndarray, n: float, torque: float) -> float:
    """``TrqToFuel_KF`` lookup; below the first torque breakpoint the first segment is
    extrapolated linearly down to zero fuel (so a drag-torque demand cuts the fuel)."""
    off = index[L_FUEL, 0]
    nx = index[L_FUEL, 1]
    t0 = flat[off + nx]
    if torque >= t0:
        return max(lookup2(flat, index, L_FUEL, n, torque), 0.0)
    t1 = flat[off + nx + 1]
    f0 = lookup2(flat, index, L_FUEL, n, t0)
    f1 = lookup2(flat, index, L_FUEL, n, t1)
    slope = (f1 - f0) / (t1 - t0)
    return max(f0 + slope * (torque - t0), 0.0)


@njit(cache=True)
def drag_torque(flat: np.ndarray, index: np.ndarray, n: float) -> float:
    """Torque demand at which the extrapolated torque-to-fuel map reaches zero fuel (<= 0)."""
    off = index[L_FUEL, 0]
    nx = index[L_FUEL, 1]
    t0 = flat[off + nx]
    t1 = flat[off + nx + 1]
    f0 = lookup2(flat, index, L_FUEL, n, t0)
    f1 = lookup2(flat, index, L_FUEL, n, t1)
    if f1 <= f0:
        return min(t0, 0.0)
    return min(t0 - f0 * (t1 - t0) / (f1 - f0), 0.0)


@njit(cache=True)
def _clip(v: float, lo: float, hi: float) -> float:
    return min(max(v, lo), hi)


@njit(cache=True)
def ecu_tick(
    es: np.ndarray,
    inp: np.ndarray,
    pedal: float,
    n: float,
    y: np.ndarray,
    flat: np.ndarray,
    index: np.ndarray,
    sc: np.ndarray,
    dt: float,
    u: np.ndarray,
) -> float:
    """One ECU task: compute the actuator commands ``u`` (in place).

    Parameters
    ----------
    es : ndarray
        ECU state (``E_*``), updated in place.
    inp : ndarray
        Inputs (``I_*`` at the start of the executive's input vector).
    pedal : float
        Accelerator pedal (%) to use when the demand source is the pedal or the driver.
    n : float
        Measured engine speed, rpm.
    y : ndarray
        Engine outputs of the last engine step (the air-flow measurement is read from it).
    flat, index, sc : ndarray
        Packed calibration (:func:`pack`).
    dt : float
        Task period, s.
    u : ndarray
        Actuator commands (fuel_mg, soi_deg, rail_bar, egr_pct, vgt_pct), written.

    Returns
    -------
    float
        1.0 if the starter is to be engaged, else 0.0.
    """
    src = int(inp[I_SRC] + 0.5)
    t_drv = inp[I_TDEM] if src == SRC_TORQUE else lookup2(flat, index, L_PEDAL, n, pedal)
    limit = LIM_NONE
    # speed governor
    if n > sc[C_SPDLIM]:
        drag = drag_torque(flat, index, n)
        if t_drv > drag:
            k = _clip(1.0 - (n - sc[C_SPDLIM]) / sc[C_DROOP], 0.0, 1.0)
            t_drv = drag + (t_drv - drag) * k
            limit = LIM_GOVERNOR
    es[E_TDRV] = t_drv

    # idle speed PID with anti-windup and tracking
    dn = (n - es[E_NPREV]) / dt
    es[E_NPREV] = n
    es[E_DNDT] += (dn - es[E_DNDT]) * dt / (DNDT_TAU + dt)
    e = sc[C_IDLE_SET] - n
    pterm = sc[C_KP] * e
    dterm = -sc[C_KD] * es[E_DNDT]
    tmax = sc[C_IDLE_TMAX]
    active = n < sc[C_IDLE_SET] + sc[C_IDLE_BAND]
    t_idle = 0.0
    if active:
        u_raw = pterm + es[E_I] + dterm
        t_idle = _clip(u_raw, -tmax, tmax)
        driver_dominant = t_drv > t_idle
        sat_up = u_raw >= tmax and e > 0.0
        sat_dn = u_raw <= -tmax and e < 0.0
        if not (driver_dominant or sat_up or sat_dn):
            es[E_I] = _clip(es[E_I] + sc[C_KI] * e * dt, -tmax, tmax)
        t_dem = max(t_drv, t_idle)
        es[E_ACTIVE] = 1.0
    else:
        # tracking: the PID would start from the (non-positive part of the) demand
        es[E_I] = _clip(min(t_drv, 0.0) - pterm - dterm, -tmax, tmax)
        t_dem = t_drv
        es[E_ACTIVE] = 0.0
    es[E_TIDLE] = t_idle
    es[E_TDEM] = t_dem

    # starter: engaged on request below the cut-off speed, for at most C_START_TMAX
    starter = 0.0
    if inp[I_START_REQ] > 0.5:
        if n < sc[C_START_NOFF] and es[E_START_T] < sc[C_START_TMAX]:
            starter = 1.0
            es[E_START_T] += dt
        else:
            inp[I_START_REQ] = 0.0
            es[E_START_T] = 0.0
    es[E_CRANK] = starter

    # torque to fuel, limiters
    fuel = fuel_for_torque(flat, index, n, t_dem)
    es[E_FUEL_MAP] = fuel
    f_fl = lookup1(flat, index, L_FMAX, n)
    w_c = y[int(sc[C_Y_WC])]
    f_smoke = 1e9
    if n > 1.0:
        air_mg = w_c * 1e6 * 120.0 / (n * sc[C_NCYL])
        f_smoke = air_mg / (sc[C_LAMBDA_MIN] * sc[C_AFS])
    es[E_FMAX_FL] = f_fl
    es[E_FMAX_SMOKE] = f_smoke
    if fuel > f_fl:
        fuel = f_fl
        limit = LIM_FULL_LOAD
    k_egr = 1.0
    if fuel > f_smoke:
        # air priority: close the EGR valve while the demand exceeds the smoke limit
        # (fully at 10 % excess) so that the turbo can build boost
        k_egr = 0.0
        if f_smoke > 1e-6:
            k_egr = _clip(1.0 - (fuel - f_smoke) / (0.1 * f_smoke), 0.0, 1.0)
        fuel = f_smoke
        limit = LIM_SMOKE
    if starter > 0.5 and n >= sc[C_START_NMIN]:
        fuel = max(fuel, sc[C_START_FUEL])
    if n < sc[C_START_NMIN]:
        fuel = 0.0  # injection not released (stalled or cranking too slowly)
    es[E_LIMIT] = limit
    if inp[I_OVR_ON] > 0.5:
        fuel = inp[I_OVR_VAL]
    # safe state: fuel ramped to zero
    if inp[I_SAFE] > 0.5:
        ramp = max(inp[I_SAFE_RAMP], dt)
        es[E_SAFE_K] = max(0.0, es[E_SAFE_K] - dt / ramp)
    else:
        es[E_SAFE_K] = 1.0
    u[0] = _clip(fuel * es[E_SAFE_K], sc[C_LO], sc[C_HI])

    # set-points of injection and air path
    for k in range(1, 5):
        v = inp[I_OVR_VAL + k]
        if inp[I_OVR_ON + k] < 0.5:
            v = lookup2(flat, index, k - 1, n, t_dem)
            if k == 3:
                v *= k_egr
        u[k] = _clip(v, sc[C_LO + k], sc[C_HI + k])
    return starter


def new_state(idle_rpm: float) -> np.ndarray:
    """An ECU state at rest at ``idle_rpm`` (integrator empty, no safe state)."""
    es = np.zeros(N_E)
    es[E_NPREV] = idle_rpm
    es[E_SAFE_K] = 1.0
    return es
