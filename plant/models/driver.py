"""The driver: speed controller (feed-forward + PI), pedal and brake, gear shifting, clutch.

A 100 Hz numba task (:func:`driver_tick`) that follows a vehicle speed demand like a test
driver on a chassis dyno.

Speed control
    A wheel-force command ``F = M a_ref + F_road(v_ref) + Kp e + Ki int(e)`` with
    ``e = v_ref - v`` and ``a_ref`` the filtered derivative of the demand. A positive force is
    turned into an engine torque through the engaged gear and then into a pedal position by
    inverting the ECU's ``PedalToTrq_KF`` at the current engine speed (the driver "knows" the
    pedal); a force below the estimated engine drag is turned into brake pedal. The integrator
    is clamped and frozen while shifting or saturated (anti-windup).
Shift strategy
    Upshift when the engine speed exceeds a pedal-dependent threshold and the next gear keeps
    the engine above a minimum; downshift when it falls below a threshold, or on kick-down
    (pedal near 100 % for a while). A minimum time in gear avoids hunting. A shift is: clutch
    open and pedal off (``t_open``), neutral and select (``t_neutral``), clutch close with
    pedal resumed (``t_close``); the clutch locks when the slip speed crosses zero.
Launch and creeping
    From standstill the driver selects 1st and engages the clutch by engine speed
    (``bite`` to ``full`` above idle), so the clutch carries what the engine gives and the
    engine cannot stall; the same slipping mode is used to creep below the speed of 1st
    gear at idle.
Stopping
    When decelerating in 1st or 2nd (or below ``v_declutch``) the driver opens the clutch,
    selects neutral and brakes; at standstill with zero demand it holds the brake.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from plant.ecu.ecu import pedal_for_torque
from plant.models.driveline import CL_LOCKED, gear_eff, gear_ratio, road_load
from plant.models.vehicle import V_JIN, V_JW, V_MASS, V_NGEAR, V_RW, V_TBRAKE

RPM = np.pi / 30.0

# --- driver parameter vector ---------------------------------------------------------------------
(
    R_KP,
    R_KI,
    R_IMAX,
    R_TAU_A,
    R_N_UP_LO,
    R_N_UP_HI,
    R_N_DOWN,
    R_N_NEXT_MIN,
    R_T_OPEN,
    R_T_NEUTRAL,
    R_T_CLOSE,
    R_BITE,
    R_FULL,
    R_V_DECLUTCH,
    R_T_MIN_GEAR,
    R_BRAKE_HOLD,
    R_IDLE,
    R_N_MAX_DOWN,
    R_T_DRAG,
    R_KICK_T,
    R_PREVIEW,
) = range(21)
N_R = 21

# --- driver state vector -------------------------------------------------------------------------
(
    Q_PHASE,
    Q_T,
    Q_TARGET,
    Q_I,
    Q_VPREV,
    Q_AFF,
    Q_PEDAL,
    Q_BRAKE,
    Q_CLUTCH,
    Q_GEAR,
    Q_TGEAR,
    Q_KICK_T,
    Q_F,
    Q_INIT,
) = range(14)
N_Q = 14

# phases
PH_DRIVE = 0  # in gear, clutch closed
PH_OPEN = 1  # clutch opening, pedal off
PH_NEUTRAL = 2  # neutral, selecting the target gear
PH_CLOSE = 3  # clutch closing in the new gear
PH_LAUNCH = 4  # 1st gear, clutch slipping by engine speed
PH_STAND = 5  # at rest, neutral, brake held
PH_COAST = 6  # rolling in neutral, clutch open


def default_params(idle_rpm: float, n_max_rpm: float, mass_kg: float) -> np.ndarray:
    """Driver parameters for an engine with ``idle_rpm`` and ``n_max_rpm`` and a vehicle mass.

    Shift speeds scale with the engine's speed range (for the pc-2.0: upshift at
    1900-2900 rpm with the pedal, downshift below 1150 rpm).
    """
    span = n_max_rpm - idle_rpm
    r = np.zeros(N_R)
    r[R_KP] = 1.2 * mass_kg  # N per m/s
    r[R_KI] = 0.35 * mass_kg  # N per m
    r[R_IMAX] = 2.5 * mass_kg  # N
    r[R_TAU_A] = 0.25  # s
    r[R_N_UP_LO] = idle_rpm + 0.27 * span
    r[R_N_UP_HI] = idle_rpm + 0.52 * span
    r[R_N_DOWN] = idle_rpm + 0.087 * span
    r[R_N_NEXT_MIN] = idle_rpm + 0.087 * span
    r[R_T_OPEN] = 0.12
    r[R_T_NEUTRAL] = 0.15
    r[R_T_CLOSE] = 0.25
    r[R_BITE] = 0.04 * span
    r[R_FULL] = 0.25 * span
    r[R_V_DECLUTCH] = 12.0  # km/h
    r[R_T_MIN_GEAR] = 2.0  # s
    r[R_BRAKE_HOLD] = 0.3
    r[R_IDLE] = idle_rpm
    r[R_N_MAX_DOWN] = idle_rpm + 0.6 * span
    r[R_T_DRAG] = 0.0  # Nm: engine drag the driver expects in overrun
    r[R_KICK_T] = 1.0  # s
    r[R_PREVIEW] = 0.0
    return r


def new_state() -> np.ndarray:
    """Driver at rest: standstill phase, neutral."""
    q = np.zeros(N_Q)
    q[Q_PHASE] = PH_STAND
    q[Q_CLUTCH] = 1.0
    return q


@njit(cache=True)
def _mass(vp: np.ndarray, i: float) -> float:
    r = vp[V_RW]
    return vp[V_MASS] + vp[V_JW] / (r * r) + vp[V_JIN] * i * i / (r * r)


@njit(cache=True)
def _gear_rpm(vp: np.ndarray, v: float, gear: int) -> float:
    return v * gear_ratio(vp, gear) / vp[V_RW] / RPM


@njit(cache=True)
def _best_gear(vp: np.ndarray, drp: np.ndarray, v: float) -> int:
    """Highest gear that keeps the engine above the downshift speed (1 if none)."""
    ng = int(vp[V_NGEAR] + 0.5)
    best = 1
    for g in range(1, ng + 1):
        if _gear_rpm(vp, v, g) >= drp[R_N_NEXT_MIN] + 100.0:
            best = g
    return best


@njit(cache=True)
def _pedal_from_force(
    vp: np.ndarray, flat: np.ndarray, index: np.ndarray, f: float, gear: int, n_e: float
) -> float:
    if gear <= 0 or f <= 0.0:
        return 0.0
    i = gear_ratio(vp, gear)
    eta = gear_eff(vp, gear)
    t_req = f * vp[V_RW] / (i * eta)
    return pedal_for_torque(flat, index, n_e, t_req)


@njit(cache=True)
def driver_tick(
    q: np.ndarray,
    drp: np.ndarray,
    vp: np.ndarray,
    flat: np.ndarray,
    index: np.ndarray,
    v: float,
    v_dem_kmh: float,
    n_e: float,
    clst: int,
    dt: float,
    safe: float,
) -> None:
    """One driver task: update pedal (%), brake (0..1), clutch (0..1) and gear in ``q``.

    Parameters
    ----------
    q : ndarray
        Driver state (``Q_*``), updated in place; the outputs are ``q[Q_PEDAL]``,
        ``q[Q_BRAKE]``, ``q[Q_CLUTCH]`` and ``q[Q_GEAR]``.
    drp : ndarray
        Driver parameters (:func:`default_params`).
    vp : ndarray
        Packed vehicle parameters.
    flat, index : ndarray
        The packed ECU calibration (for the pedal map).
    v : float
        Vehicle speed, m/s.
    v_dem_kmh : float
        Speed demand, km/h.
    n_e : float
        Engine speed, rpm.
    clst : int
        Clutch state (0 open, 1 slipping, 2 locked).
    dt : float
        Task period, s.
    safe : float
        1.0 in the plant's safe state: pedal off, declutch, brake to a stop.
    """
    v_ref = max(v_dem_kmh, 0.0) / 3.6
    if q[Q_INIT] < 0.5:
        q[Q_VPREV] = v_dem_kmh
        q[Q_INIT] = 1.0
    a_raw = (v_dem_kmh - q[Q_VPREV]) / 3.6 / dt
    q[Q_VPREV] = v_dem_kmh
    q[Q_AFF] += (a_raw - q[Q_AFF]) * dt / (drp[R_TAU_A] + dt)
    phase = int(q[Q_PHASE] + 0.5)
    gear = int(q[Q_GEAR] + 0.5)
    q[Q_T] += dt
    q[Q_TGEAR] += dt
    idle = drp[R_IDLE]
    v_kmh = v * 3.6

    if safe > 0.5:
        q[Q_PEDAL] = 0.0
        q[Q_CLUTCH] = 0.0
        q[Q_GEAR] = 0.0
        q[Q_BRAKE] = 0.5 if v > 0.01 else drp[R_BRAKE_HOLD]
        q[Q_PHASE] = PH_COAST if v > 0.01 else PH_STAND
        q[Q_I] = 0.0
        q[Q_T] = 0.0
        return

    # force command: feed-forward + PI
    g_ff = gear if gear > 0 else max(int(q[Q_TARGET] + 0.5), 1)
    m = _mass(vp, gear_ratio(vp, g_ff))
    e = v_ref - v
    f_ff = m * q[Q_AFF]
    if v_ref > 0.01:
        f_ff += road_load(vp, v_ref)
    f = f_ff + drp[R_KP] * e + q[Q_I]
    integrate = phase in (PH_DRIVE, PH_LAUNCH, PH_COAST)
    if v_ref <= 0.01 and v < 0.3:
        integrate = False
        q[Q_I] *= 0.9
    if integrate:
        q[Q_I] = min(max(q[Q_I] + drp[R_KI] * e * dt, -drp[R_IMAX]), drp[R_IMAX])
    q[Q_F] = f

    # --- phase transitions -------------------------------------------------------------------
    if phase == PH_STAND:
        q[Q_GEAR] = 0.0
        q[Q_CLUTCH] = 1.0
        q[Q_PEDAL] = 0.0
        q[Q_BRAKE] = drp[R_BRAKE_HOLD]
        q[Q_I] = 0.0
        if v_dem_kmh > 0.05 or q[Q_AFF] > 0.05:
            q[Q_TARGET] = 1.0
            q[Q_PHASE] = PH_OPEN
            q[Q_T] = 0.0
        return

    if phase == PH_COAST:
        q[Q_GEAR] = 0.0
        q[Q_CLUTCH] = max(0.0, q[Q_CLUTCH] - dt / drp[R_T_OPEN])
        q[Q_PEDAL] = 0.0
        q[Q_BRAKE] = min(max(-f * vp[V_RW] / vp[V_TBRAKE], 0.0), 1.0)
        if v < 0.05 and v_ref < 0.05:
            q[Q_PHASE] = PH_STAND
            q[Q_T] = 0.0
        elif f > 0.0 and v_ref > v - 0.3 and q[Q_T] > 0.3:
            # resume: pick a gear for the current speed
            g = _best_gear(vp, drp, v)
            q[Q_TARGET] = g
            q[Q_PHASE] = PH_NEUTRAL
            q[Q_T] = 0.0
        return

    if phase == PH_OPEN:
        q[Q_PEDAL] = 0.0
        q[Q_BRAKE] = min(max(-f * vp[V_RW] / vp[V_TBRAKE], 0.0), 1.0)
        q[Q_CLUTCH] = max(0.0, 1.0 - q[Q_T] / drp[R_T_OPEN])
        if q[Q_T] >= drp[R_T_OPEN]:
            q[Q_CLUTCH] = 0.0
            q[Q_GEAR] = 0.0
            q[Q_PHASE] = PH_NEUTRAL
            q[Q_T] = 0.0
        return

    if phase == PH_NEUTRAL:
        q[Q_PEDAL] = 0.0
        q[Q_CLUTCH] = 0.0
        q[Q_GEAR] = 0.0
        q[Q_BRAKE] = min(max(-f * vp[V_RW] / vp[V_TBRAKE], 0.0), 1.0)
        if q[Q_T] >= drp[R_T_NEUTRAL]:
            tg = int(q[Q_TARGET] + 0.5)
            q[Q_GEAR] = tg
            q[Q_TGEAR] = 0.0
            q[Q_T] = 0.0
            if tg == 1 and _gear_rpm(vp, v, 1) < idle + drp[R_FULL]:
                q[Q_PHASE] = PH_LAUNCH
            else:
                q[Q_PHASE] = PH_CLOSE
        return

    if phase == PH_CLOSE:
        k = min(q[Q_T] / drp[R_T_CLOSE], 1.0)
        q[Q_CLUTCH] = k
        p = _pedal_from_force(vp, flat, index, f, gear, n_e)
        q[Q_PEDAL] = p * k
        q[Q_BRAKE] = (
            min(max(-(f + drp[R_T_DRAG]) * vp[V_RW] / vp[V_TBRAKE], 0.0), 1.0) if f < 0.0 else 0.0
        )
        if k >= 1.0 and (clst == CL_LOCKED or q[Q_T] > drp[R_T_CLOSE] + 0.5):
            q[Q_PHASE] = PH_DRIVE
            q[Q_T] = 0.0
        return

    # --- in gear: drive or launch -------------------------------------------------------------
    n_g = _gear_rpm(vp, v, gear)
    if phase == PH_LAUNCH:
        k = (n_e - idle - drp[R_BITE]) / drp[R_FULL]
        q[Q_CLUTCH] = min(max(k, 0.0), 1.0)
        if clst == CL_LOCKED and n_g > idle:
            q[Q_PHASE] = PH_DRIVE
            q[Q_T] = 0.0
            q[Q_CLUTCH] = 1.0
    else:
        q[Q_CLUTCH] = min(1.0, q[Q_CLUTCH] + dt / 0.2)

    # pedal and brake
    if f >= 0.0:
        q[Q_PEDAL] = _pedal_from_force(vp, flat, index, f, gear, n_e)
        q[Q_BRAKE] = 0.0
    else:
        q[Q_PEDAL] = 0.0
        q[Q_BRAKE] = min(max(-f * vp[V_RW] / vp[V_TBRAKE], 0.0), 1.0)
    if q[Q_PEDAL] > 99.0:
        q[Q_KICK_T] += dt
        if e > 0.0:
            q[Q_I] -= drp[R_KI] * e * dt  # saturated: undo the integration (anti-windup)
    else:
        q[Q_KICK_T] = 0.0

    ng = int(vp[V_NGEAR] + 0.5)
    decel = f < 0.0 or v_ref < v - 0.5
    # stopping: declutch in low gears or at low speed
    if decel and (v_kmh < drp[R_V_DECLUTCH] or (gear <= 2 and n_g < idle + 150.0) or v_ref < 0.01):
        q[Q_PHASE] = PH_COAST
        q[Q_T] = 0.0
        q[Q_PEDAL] = 0.0
        return
    if phase == PH_LAUNCH:
        return
    if gear == 1 and n_g < idle - 30.0 and not decel:
        q[Q_PHASE] = PH_LAUNCH
        q[Q_T] = 0.0
        return
    # shifting
    pedal_frac = q[Q_PEDAL] / 100.0
    n_up = drp[R_N_UP_LO] + (drp[R_N_UP_HI] - drp[R_N_UP_LO]) * min(max(pedal_frac, 0.0), 1.0)
    target = gear
    if (
        gear < ng
        and q[Q_TGEAR] > drp[R_T_MIN_GEAR]
        and n_g > n_up
        and _gear_rpm(vp, v, gear + 1) > drp[R_N_NEXT_MIN]
    ):
        target = gear + 1
    elif gear > 1 and n_g < drp[R_N_DOWN] and not (decel and gear <= 2):
        target = gear - 1
        while target > 1 and _gear_rpm(vp, v, target) < drp[R_N_DOWN]:
            target -= 1
    elif (
        gear > 1 and q[Q_KICK_T] > drp[R_KICK_T] and _gear_rpm(vp, v, gear - 1) < drp[R_N_MAX_DOWN]
    ):
        target = gear - 1
    if target != gear:
        q[Q_TARGET] = target
        q[Q_PHASE] = PH_OPEN
        q[Q_T] = 0.0
        q[Q_KICK_T] = 0.0
