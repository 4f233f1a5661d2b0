"""Crankshaft, clutch, gearbox, final drive, wheels, brakes and the dynamometer (numba kernel).

Everything here runs inside the executive's 1 kHz numba loop: plain functions on ``float64``
arrays. The driveline state vector (``S_*`` indices) and the parameter vector
(:mod:`plant.models.vehicle`) are flat arrays.

Physics
-------
Crankshaft: ``J_e dw_e/dt = T_e + T_starter - T_load`` with ``T_load`` the clutch torque
(vehicle coupled) or the dynamometer torque. The engine never turns backwards (``w_e >= 0``).

Clutch, three states (stick-slip friction model):

* **open** - capacity below 1e-6 Nm or neutral gear: no torque.
* **slipping** - kinetic friction ``T_c = mu_k * T_cap * sign(w_e - w_in)``, with the static
  capacity ``T_cap = clutch_pos * T_cap_max``.
* **locked** - engine and vehicle inertias are coupled: ``w_in = w_e`` and
  ``(J_e + J_in + M r^2 / (i^2 eta)) dw_e/dt = T_e + T_st - F_road r / (i eta)``;
  the transmitted torque follows from the engine side. The clutch unlocks when that torque
  exceeds the static capacity and locks when the slip speed crosses zero while the torque
  needed to stay locked is within the capacity (speeds merged conserving momentum).

Gearbox and final drive: ``w_in = v i / r`` with ``i = ratio[gear] * final_drive`` when in
gear; efficiency ``eta = eta_gear * eta_fd`` on the power flow (driving: ``T_w = T_c i eta``;
overrun: ``T_w = T_c i / eta``).

Vehicle: ``M dv/dt = T_w / r - (f0 + f1 v + f2 v^2) - F_brake`` with
``M = m + J_w / r^2 + J_in i^2 / r^2``; rolling resistance and brakes are static friction at
standstill (the car does not roll backwards, no reverse gear).

Dynamometer: speed mode holds the engine speed at a set-point ramped at a finite rate
(kinematic, ideal speed control; the dyno torque is what that takes); torque mode applies a
load torque. Integration of the continuous parts is explicit Euler or classic RK4 with the
engine torque held over the step (the engine kernel advances its own states).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from plant.models.vehicle import (
    V_DYNO_RATE,
    V_ETAFD,
    V_ETAG,
    V_F0,
    V_F1,
    V_F2,
    V_IFD,
    V_JE,
    V_JIN,
    V_JW,
    V_MASS,
    V_MUK,
    V_NST0,
    V_RATIO,
    V_RW,
    V_TBRAKE,
    V_TCLMAX,
    V_TST0,
)

RPM = math.pi / 30.0  # rad/s per rpm

# --- driveline state vector --------------------------------------------------------------------
S_WE = 0  # engine speed, rad/s
S_WIN = 1  # gearbox input (clutch disc) speed, rad/s
S_V = 2  # vehicle speed, m/s
S_X = 3  # distance, m
S_CLST = 4  # clutch state: 0 open, 1 slipping, 2 locked
S_GEAR = 5  # engaged gear, 0 = neutral
S_CLPOS = 6  # clutch engagement 0..1 (actuator / driver's foot)
S_BRAKE = 7  # brake pedal 0..1
S_TCL = 8  # torque through the clutch, Nm (engine -> gearbox positive)
S_TLOAD = 9  # load torque on the crankshaft (clutch or dyno), Nm
S_TST = 10  # starter torque, Nm
S_STARTER = 11  # starter engaged 0/1
S_TE = 12  # engine brake torque used in the last step, Nm
S_ACC = 13  # vehicle acceleration, m/s2
S_WEXT = 14  # part="vehicle", M-alpha: last external engine speed, rad/s
S_AEXT = 15  # ... its filtered derivative, rad/s2
S_DYNO_SET = 16  # dyno speed set-point after the ramp, rpm
S_TDYNO = 17  # torque the dyno applies to the engine, Nm
S_DYNO_TARGET = 18  # target of the ramp, rpm
S_DYNO_RATE = 19  # ramp rate in use, rpm/s
N_S = 20

CL_OPEN = 0
CL_SLIP = 1
CL_LOCKED = 2

# --- kernel modes (part x dyno mode) -------------------------------------------------------
K_COUPLED = 0  # engine + clutch + vehicle (part both; dyno off or "vehicle" = M-alpha)
K_DYNO_SPEED = 1  # engine held at speed by the dyno, vehicle decoupled
K_DYNO_TORQUE = 2  # engine loaded by the dyno torque, vehicle decoupled
K_VEH_MALPHA = 3  # part vehicle: engine speed from outside, clutch torque is the load set-point
K_VEH_NALPHA = 4  # part vehicle: engine torque from outside, engine speed is the speed set-point

LOCK_TOL = 0.3  # rad/s: slip speed below which the clutch may lock
EXT_ACC_TAU = 0.02  # s: filter of the external speed derivative (M-alpha)


@njit(cache=True)
def gear_ratio(vp: np.ndarray, gear: int) -> float:
    """Total ratio engine -> wheel in ``gear`` (0 in neutral)."""
    if gear <= 0:
        return 0.0
    return vp[V_RATIO + gear] * vp[V_IFD]


@njit(cache=True)
def gear_eff(vp: np.ndarray, gear: int) -> float:
    """Total efficiency of gear and final drive."""
    if gear <= 0:
        return 1.0
    return vp[V_ETAG + gear] * vp[V_ETAFD]


@njit(cache=True)
def road_load(vp: np.ndarray, v: float) -> float:
    """Road-load force (N) at ``v`` m/s (v >= 0)."""
    return vp[V_F0] + vp[V_F1] * v + vp[V_F2] * v * v


@njit(cache=True)
def starter_torque(vp: np.ndarray, on: float, w_e: float) -> float:
    """Starter torque (Nm) at engine speed ``w_e`` (linear torque-speed line)."""
    if on < 0.5:
        return 0.0
    n = w_e / RPM
    return vp[V_TST0] * max(0.0, 1.0 - n / vp[V_NST0])


@njit(cache=True)
def _mass(vp: np.ndarray, i: float) -> float:
    r = vp[V_RW]
    return vp[V_MASS] + vp[V_JW] / (r * r) + vp[V_JIN] * i * i / (r * r)


@njit(cache=True)
def _wheel_force(t_cl: float, i: float, eta: float, r: float) -> float:
    if t_cl >= 0.0:
        return t_cl * i * eta / r
    return t_cl * i / eta / r


@njit(cache=True)
def _vehicle_acc(vp: np.ndarray, v: float, f_drive: float, brake: float, i: float) -> float:
    """Vehicle acceleration for a driving force at the wheels, with static friction at rest."""
    m = _mass(vp, i)
    f_brake = vp[V_TBRAKE] * brake / vp[V_RW]
    if v <= 1e-6:
        if f_drive <= vp[V_F0] + f_brake:
            return 0.0
        return (f_drive - vp[V_F0] - f_brake) / m
    return (f_drive - road_load(vp, v) - f_brake) / m


@njit(cache=True)
def _locked(
    vp: np.ndarray, v: float, t_eng: float, brake: float, i: float, eta: float, je: float
) -> tuple[float, float]:
    """Engine acceleration and clutch torque with the clutch locked in gear."""
    r = vp[V_RW]
    m = vp[V_MASS] + vp[V_JW] / (r * r)
    jin = vp[V_JIN]
    f_brake = vp[V_TBRAKE] * brake / r
    if v <= 1e-6:
        # at rest: rolling resistance and brakes are static friction
        e0 = eta if t_eng >= 0.0 else 1.0 / eta
        if t_eng * i * e0 / r <= vp[V_F0] + f_brake:
            return 0.0, t_eng
        f_res = vp[V_F0] + f_brake
    else:
        f_res = road_load(vp, v) + f_brake
    e = eta
    alpha = 0.0
    t_c = 0.0
    for _ in range(2):
        jv = jin + m * r * r / (i * i * e)
        alpha = (t_eng - f_res * r / (i * e)) / (je + jv)
        t_c = t_eng - je * alpha
        if (t_c >= 0.0) == (e == eta):
            return alpha, t_c
        e = 1.0 / eta
    return alpha, t_c


@njit(cache=True)
def _derivs(
    vp: np.ndarray,
    mode: int,
    clst: int,
    we: float,
    v: float,
    t_eng: float,
    t_ext: float,
    brake: float,
    gear: int,
    cap_k: float,
    je: float,
) -> tuple[float, float, float]:
    """(dw_e/dt, dv/dt, clutch torque) for the continuous parts in a fixed clutch state."""
    i = gear_ratio(vp, gear)
    eta = gear_eff(vp, gear)
    r = vp[V_RW]
    if mode == K_DYNO_TORQUE:
        dwe = (t_eng - t_ext) / je
        return dwe, _vehicle_acc(vp, v, 0.0, brake, 0.0), 0.0
    if gear <= 0 or clst == CL_OPEN:
        return t_eng / je, _vehicle_acc(vp, v, 0.0, brake, i), 0.0
    if clst == CL_LOCKED:
        alpha, t_c = _locked(vp, v, t_eng, brake, i, eta, je)
        return alpha, alpha * r / i, t_c
    w_in = v * i / r
    slip = we - w_in
    t_c = cap_k if slip > 0.0 else -cap_k
    if slip == 0.0:
        t_c = 0.0
    dwe = (t_eng - t_c) / je
    return dwe, _vehicle_acc(vp, v, _wheel_force(t_c, i, eta, r), brake, i), t_c


@njit(cache=True)
def driveline_step(
    ds: np.ndarray,
    vp: np.ndarray,
    t_eng: float,
    dt: float,
    method: int,
    mode: int,
    t_dyno: float,
    w_ext: float,
) -> None:
    """Advance the crankshaft, clutch, gearbox, vehicle and dyno by ``dt``.

    Parameters
    ----------
    ds : ndarray
        Driveline state (``S_*``), updated in place. The driver / ECU set ``S_GEAR``,
        ``S_CLPOS``, ``S_BRAKE``, ``S_STARTER`` between steps.
    vp : ndarray
        Packed vehicle parameters (:func:`plant.models.vehicle.pack`).
    t_eng : float
        Engine brake torque (Nm) over the step (in ``K_VEH_NALPHA``: the measured engine
        torque from outside).
    dt : float
        Step, s.
    method : int
        0 explicit Euler, 1 RK4.
    mode : int
        ``K_*`` kernel mode.
    t_dyno : float
        Dyno load torque (Nm) in ``K_DYNO_TORQUE``.
    w_ext : float
        External engine speed (rad/s) in ``K_VEH_MALPHA``.
    """
    je = vp[V_JE]
    gear = int(ds[S_GEAR] + 0.5)
    i = gear_ratio(vp, gear)
    eta = gear_eff(vp, gear)
    r = vp[V_RW]
    brake = ds[S_BRAKE]
    cap_s = ds[S_CLPOS] * vp[V_TCLMAX]
    cap_k = cap_s * vp[V_MUK]
    we = ds[S_WE]
    v = ds[S_V]
    if mode == K_VEH_MALPHA:
        # the engine speed is imposed from outside; its derivative is filtered
        a_raw = (w_ext - ds[S_WEXT]) / dt
        ds[S_AEXT] += (a_raw - ds[S_AEXT]) * dt / (EXT_ACC_TAU + dt)
        ds[S_WEXT] = w_ext
        we = w_ext
    t_st = starter_torque(vp, ds[S_STARTER], we)
    if mode in (K_VEH_MALPHA, K_VEH_NALPHA):
        t_st = 0.0
    ds[S_TST] = t_st
    t_e = t_eng + t_st
    ds[S_TE] = t_eng

    # --- dyno speed mode: kinematic speed, vehicle decoupled --------------------------------
    if mode == K_DYNO_SPEED:
        n_old = ds[S_DYNO_SET]
        target = ds[S_DYNO_TARGET]
        step = ds[S_DYNO_RATE] * dt if ds[S_DYNO_RATE] > 0 else vp[V_DYNO_RATE] * dt
        if target > n_old + step:
            n_new = n_old + step
        elif target < n_old - step:
            n_new = n_old - step
        else:
            n_new = target
        ds[S_DYNO_SET] = n_new
        alpha = (n_new - n_old) * RPM / dt
        ds[S_WE] = n_new * RPM
        ds[S_TDYNO] = t_e - je * alpha
        ds[S_TLOAD] = ds[S_TDYNO]
        ds[S_TCL] = 0.0
        ds[S_CLST] = CL_OPEN if ds[S_CLPOS] < 1e-6 or gear == 0 else CL_SLIP
        _coast(ds, vp, dt, method, brake)
        return

    if gear <= 0 or mode == K_DYNO_TORQUE:
        # neutral (or engine on the dyno): clutch carries no torque
        clst = CL_OPEN
        if gear <= 0 and ds[S_CLPOS] > 0.5 and mode != K_DYNO_TORQUE:
            clst = CL_LOCKED  # disc turns with the engine, no load in neutral
        ds[S_CLST] = clst
        t_ld = t_dyno if mode == K_DYNO_TORQUE else 0.0
        if mode == K_VEH_MALPHA:
            ds[S_WE] = we
        else:
            dwe = (t_e - t_ld) / je
            ds[S_WE] = max(0.0, we + dwe * dt)
        ds[S_TDYNO] = t_ld if mode == K_DYNO_TORQUE else 0.0
        ds[S_TLOAD] = t_ld
        ds[S_TCL] = 0.0
        ds[S_WIN] = ds[S_WE] if clst == CL_LOCKED else ds[S_V] * i / r
        _coast(ds, vp, dt, method, brake)
        return

    # --- in gear ------------------------------------------------------------------------------
    clst = int(ds[S_CLST] + 0.5)
    w_in = v * i / r
    if cap_s < 1e-6:
        clst = CL_OPEN
    elif clst == CL_OPEN:
        clst = CL_SLIP
    if clst == CL_LOCKED:
        if mode == K_VEH_MALPHA:
            t_req = _malpha_locked_torque(vp, v, ds[S_AEXT], brake, i, eta)
        else:
            alpha, t_req = _locked(vp, v, t_e, brake, i, eta, je)
        if abs(t_req) > cap_s:
            clst = CL_SLIP
    slip_old = we - w_in

    if mode == K_VEH_MALPHA:
        # engine side is outside: only the vehicle is integrated
        if clst == CL_LOCKED:
            t_c = _malpha_locked_torque(vp, v, ds[S_AEXT], brake, i, eta)
            v_new = we * r / i
            ds[S_ACC] = (v_new - v) / dt
            ds[S_V] = v_new
        else:
            t_c = 0.0
            if clst == CL_SLIP:
                t_c = cap_k if slip_old > 0.0 else -cap_k
            acc = _vehicle_acc(vp, v, _wheel_force(t_c, i, eta, r), brake, i)
            ds[S_ACC] = acc
            ds[S_V] = max(0.0, v + acc * dt)
            slip_new = we - ds[S_V] * i / r
            if clst == CL_SLIP and (slip_new * slip_old <= 0.0 or abs(slip_new) < LOCK_TOL):
                t_need = _malpha_locked_torque(vp, ds[S_V], ds[S_AEXT], brake, i, eta)
                if abs(t_need) <= cap_s:
                    clst = CL_LOCKED
                    ds[S_V] = we * r / i
                    t_c = t_need
        ds[S_X] += ds[S_V] * dt
        ds[S_TCL] = t_c
        ds[S_TLOAD] = t_c
        ds[S_CLST] = clst
        ds[S_WIN] = ds[S_V] * i / r
        ds[S_WE] = we
        return

    # coupled engine + vehicle (or N-alpha with the measured torque)
    if method == 1:
        k1w, k1v, t_c = _derivs(vp, K_COUPLED, clst, we, v, t_e, 0.0, brake, gear, cap_k, je)
        k2w, k2v, _ = _derivs(
            vp,
            K_COUPLED,
            clst,
            we + 0.5 * dt * k1w,
            v + 0.5 * dt * k1v,
            t_e,
            0.0,
            brake,
            gear,
            cap_k,
            je,
        )
        k3w, k3v, _ = _derivs(
            vp,
            K_COUPLED,
            clst,
            we + 0.5 * dt * k2w,
            v + 0.5 * dt * k2v,
            t_e,
            0.0,
            brake,
            gear,
            cap_k,
            je,
        )
        k4w, k4v, _ = _derivs(
            vp, K_COUPLED, clst, we + dt * k3w, v + dt * k3v, t_e, 0.0, brake, gear, cap_k, je
        )
        dwe = (k1w + 2.0 * k2w + 2.0 * k3w + k4w) / 6.0
        dv = (k1v + 2.0 * k2v + 2.0 * k3v + k4v) / 6.0
    else:
        dwe, dv, t_c = _derivs(vp, K_COUPLED, clst, we, v, t_e, 0.0, brake, gear, cap_k, je)
    we_new = max(0.0, we + dwe * dt)
    v_new = max(0.0, v + dv * dt)
    if clst == CL_LOCKED:
        v_new = we_new * r / i
    elif clst == CL_SLIP:
        slip_new = we_new - v_new * i / r
        if slip_new * slip_old <= 0.0 or abs(slip_new) < LOCK_TOL:
            # try to lock: merge the speeds conserving angular momentum
            m = vp[V_MASS] + vp[V_JW] / (r * r)
            jv = vp[V_JIN] + m * r * r / (i * i)
            w = (je * we_new + jv * v_new * i / r) / (je + jv)
            _, t_need = _locked(vp, w * r / i, t_e, brake, i, eta, je)
            if abs(t_need) <= cap_s:
                clst = CL_LOCKED
                we_new = w
                v_new = w * r / i
                t_c = t_need
    ds[S_ACC] = (v_new - v) / dt
    ds[S_WE] = we_new
    ds[S_V] = v_new
    ds[S_X] += v_new * dt
    ds[S_WIN] = v_new * i / r
    ds[S_TCL] = t_c
    ds[S_TLOAD] = t_c
    ds[S_TDYNO] = 0.0
    ds[S_CLST] = clst


@njit(cache=True)
def _malpha_locked_torque(
    vp: np.ndarray, v: float, alpha: float, brake: float, i: float, eta: float
) -> float:
    """Clutch torque that keeps the vehicle locked to an imposed engine acceleration."""
    r = vp[V_RW]
    m = _mass(vp, i)
    f_brake = vp[V_TBRAKE] * brake / r
    f_res = road_load(vp, v) + f_brake if v > 1e-6 else 0.0
    f_w = m * alpha * r / i + f_res
    t_c = f_w * r / (i * eta)
    if t_c < 0.0:
        t_c = f_w * r * eta / i
    return t_c


@njit(cache=True)
def _coast(ds: np.ndarray, vp: np.ndarray, dt: float, method: int, brake: float) -> None:
    """Vehicle decoupled from the engine: rolls on road load and brakes."""
    v = ds[S_V]
    if method == 1:
        k1 = _vehicle_acc(vp, v, 0.0, brake, 0.0)
        k2 = _vehicle_acc(vp, max(0.0, v + 0.5 * dt * k1), 0.0, brake, 0.0)
        k3 = _vehicle_acc(vp, max(0.0, v + 0.5 * dt * k2), 0.0, brake, 0.0)
        k4 = _vehicle_acc(vp, max(0.0, v + dt * k3), 0.0, brake, 0.0)
        acc = (k1 + 2.0 * k2 + 2.0 * k3 + k4) / 6.0
    else:
        acc = _vehicle_acc(vp, v, 0.0, brake, 0.0)
    v_new = max(0.0, v + acc * dt)
    ds[S_ACC] = (v_new - v) / dt
    ds[S_V] = v_new
    ds[S_X] += v_new * dt
    gear = int(ds[S_GEAR] + 0.5)
    if gear > 0 and ds[S_CLST] != CL_LOCKED:
        ds[S_WIN] = v_new * gear_ratio(vp, gear) / vp[V_RW]


def new_state() -> np.ndarray:
    """A zero driveline state (engine stopped, vehicle at rest, neutral, clutch open)."""
    return np.zeros(N_S)
