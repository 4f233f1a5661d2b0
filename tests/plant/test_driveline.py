"""Driveline kernel: clutch states, gear kinematics, road load, brakes, dyno modes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from plant.models import driveline as dl
from plant.models import vehicle as veh

DT = 1e-3
RPM = math.pi / 30.0


@pytest.fixture
def vp() -> np.ndarray:
    return veh.pack(veh.vehicle("car-1600"), 0.18)


def state(**kw: float) -> np.ndarray:
    ds = dl.new_state()
    for k, v in kw.items():
        ds[getattr(dl, k)] = v
    return ds


def run(ds, vp, t_eng, n, mode=dl.K_COUPLED, method=0, t_dyno=0.0, w_ext=0.0):
    for _ in range(n):
        dl.driveline_step(ds, vp, t_eng, DT, method, mode, t_dyno, w_ext)
    return ds


def test_clutch_open_engine_free(vp):
    ds = state(S_WE=800 * RPM, S_GEAR=1, S_CLPOS=0.0)
    run(ds, vp, 18.0, 100)
    assert ds[dl.S_CLST] == dl.CL_OPEN
    assert ds[dl.S_TCL] == 0.0
    # J dw/dt = T: 0.1 s at 18 Nm on 0.18 kg m2 -> +10 rad/s
    assert ds[dl.S_WE] == pytest.approx(800 * RPM + 10.0, rel=1e-9)
    assert ds[dl.S_V] == 0.0


def test_clutch_slips_then_locks_and_speeds_equal(vp):
    v = veh.vehicle("car-1600")
    ds = state(S_WE=1200 * RPM, S_GEAR=1, S_CLPOS=0.3, S_CLST=dl.CL_OPEN)
    run(ds, vp, 60.0, 1)
    assert ds[dl.S_CLST] == dl.CL_SLIP
    # kinetic friction torque = mu_k * capacity, engine side decelerates
    assert ds[dl.S_TCL] == pytest.approx(0.3 * v.clutch_capacity_nm * v.clutch_kinetic_ratio)
    states = []
    for _ in range(5000):
        dl.driveline_step(ds, vp, 60.0, DT, 0, dl.K_COUPLED, 0.0, 0.0)
        states.append(int(ds[dl.S_CLST]))
    assert dl.CL_LOCKED in states
    # once locked it stays locked (torque within capacity)
    first = states.index(dl.CL_LOCKED)
    assert all(s == dl.CL_LOCKED for s in states[first:])
    i = dl.gear_ratio(vp, 1)
    w_in = ds[dl.S_V] * i / v.wheel_radius_m
    assert ds[dl.S_WE] == pytest.approx(w_in, rel=1e-12)
    assert ds[dl.S_WIN] == pytest.approx(ds[dl.S_WE], rel=1e-12)


def test_locked_clutch_unlocks_above_capacity(vp):
    v = veh.vehicle("car-1600")
    i = dl.gear_ratio(vp, 2)
    w = 2000 * RPM
    ds = state(S_WE=w, S_GEAR=2, S_CLPOS=0.2, S_CLST=dl.CL_LOCKED, S_V=w * v.wheel_radius_m / i)
    run(ds, vp, 50.0, 10)
    assert ds[dl.S_CLST] == dl.CL_LOCKED
    # 300 Nm cannot go through 0.2 * 550 = 110 Nm of capacity
    run(ds, vp, 300.0, 1)
    assert ds[dl.S_CLST] == dl.CL_SLIP
    run(ds, vp, 300.0, 50)
    assert ds[dl.S_WE] > ds[dl.S_WIN] + 1.0  # the engine flares


@pytest.mark.parametrize("gear", [1, 3, 6])
def test_gear_ratio_kinematics(vp, gear):
    v = veh.vehicle("car-1600")
    w = 1500 * RPM
    i = v.ratios[gear - 1] * v.final_drive
    ds = state(S_WE=w, S_GEAR=gear, S_CLPOS=1.0, S_CLST=dl.CL_LOCKED, S_V=w * v.wheel_radius_m / i)
    run(ds, vp, 80.0, 200)
    assert ds[dl.S_CLST] == dl.CL_LOCKED
    kmh = ds[dl.S_V] * 3.6
    assert kmh == pytest.approx(v.kmh_per_1000rpm(gear) * ds[dl.S_WE] / RPM / 1000, rel=1e-9)
    assert dl.gear_ratio(vp, 0) == 0.0


def test_locked_acceleration_matches_lumped_inertia(vp):
    v = veh.vehicle("car-1600")
    gear = 2
    i = v.ratios[gear - 1] * v.final_drive
    eta = v.gear_eff[gear - 1] * v.final_drive_eff
    r = v.wheel_radius_m
    w = 2000 * RPM
    vv = w * r / i
    ds = state(S_WE=w, S_GEAR=gear, S_CLPOS=1.0, S_CLST=dl.CL_LOCKED, S_V=vv)
    t = 100.0
    run(ds, vp, t, 1)
    m = v.mass_kg + v.wheel_inertia_kgm2 / r**2
    f_road = float(v.road_load_n(vv * 3.6))
    j_tot = 0.18 + v.input_inertia_kgm2 + m * r**2 / (i**2 * eta)
    alpha = (t - f_road * r / (i * eta)) / j_tot
    assert (ds[dl.S_WE] - w) / DT == pytest.approx(alpha, rel=1e-6)
    # the clutch carries the engine torque minus what accelerates the engine itself
    assert ds[dl.S_TCL] == pytest.approx(t - 0.18 * alpha, rel=1e-6)


def test_road_load_coast_down_matches_ode(vp):
    v = veh.vehicle("car-1600")
    v0 = 100 / 3.6
    ds = state(S_V=v0, S_GEAR=0)
    run(ds, vp, 0.0, 20000, method=1)  # 20 s in neutral
    m = v.mass_kg + v.wheel_inertia_kgm2 / v.wheel_radius_m**2

    def f(_t, y):
        return [-float(v.road_load_n(y[0] * 3.6)) / m]

    ref = solve_ivp(f, (0, 20.0), [v0], rtol=1e-10, atol=1e-12).y[0, -1]
    assert ds[dl.S_V] == pytest.approx(ref, rel=1e-6)
    # coast-down deceleration at 100 km/h ~ F/m (WLTP road load of the 1600 kg car)
    assert ds[dl.S_V] < v0


def test_brake_stops_and_holds(vp):
    ds = state(S_V=10.0, S_GEAR=0, S_BRAKE=0.5)
    run(ds, vp, 0.0, 3000)
    assert ds[dl.S_V] == 0.0
    # standing still in gear with a locked clutch and small torque: held by static friction
    ds = state(S_V=0.0, S_WE=0.0, S_GEAR=1, S_CLPOS=1.0, S_CLST=dl.CL_LOCKED, S_BRAKE=0.3)
    run(ds, vp, 20.0, 100)
    assert ds[dl.S_V] == 0.0


def test_dyno_speed_mode_ramps_and_reports_load(vp):
    ds = state(S_WE=1000 * RPM, S_DYNO_SET=1000.0, S_DYNO_TARGET=2000.0, S_DYNO_RATE=1000.0)
    run(ds, vp, 50.0, 500, mode=dl.K_DYNO_SPEED)
    assert ds[dl.S_WE] / RPM == pytest.approx(1500.0, abs=1e-6)
    # dyno torque = engine torque - J alpha (alpha = 1000 rpm/s)
    assert ds[dl.S_TDYNO] == pytest.approx(50.0 - 0.18 * 1000 * RPM, rel=1e-9)
    run(ds, vp, 50.0, 1000, mode=dl.K_DYNO_SPEED)
    assert ds[dl.S_WE] / RPM == pytest.approx(2000.0, abs=1e-6)
    assert ds[dl.S_TDYNO] == pytest.approx(50.0)


def test_dyno_torque_mode_and_no_reverse(vp):
    ds = state(S_WE=100 * RPM)
    run(ds, vp, 10.0, 1000, mode=dl.K_DYNO_TORQUE, t_dyno=40.0)
    assert ds[dl.S_WE] == 0.0  # stalled, never negative
    ds = state(S_WE=1000 * RPM)
    run(ds, vp, 40.0, 1000, mode=dl.K_DYNO_TORQUE, t_dyno=40.0)
    assert ds[dl.S_WE] == pytest.approx(1000 * RPM)


def test_starter_torque_line(vp):
    v = veh.vehicle("car-1600")
    assert dl.starter_torque(vp, 1.0, 0.0) == pytest.approx(v.starter_torque_nm)
    assert dl.starter_torque(vp, 1.0, 0.5 * v.starter_noload_rpm * RPM) == pytest.approx(
        0.5 * v.starter_torque_nm
    )
    assert dl.starter_torque(vp, 1.0, 2 * v.starter_noload_rpm * RPM) == 0.0
    assert dl.starter_torque(vp, 0.0, 0.0) == 0.0


def test_malpha_locked_load_matches_vehicle(vp):
    """M-alpha: the clutch torque computed from an imposed engine speed equals the torque the
    coupled simulation transmits for the same motion."""
    v = veh.vehicle("car-1600")
    gear = 3
    i = v.ratios[gear - 1] * v.final_drive
    w = 1800 * RPM
    vv = w * v.wheel_radius_m / i
    coupled = state(S_WE=w, S_GEAR=gear, S_CLPOS=1.0, S_CLST=dl.CL_LOCKED, S_V=vv)
    malpha = state(S_WE=w, S_GEAR=gear, S_CLPOS=1.0, S_CLST=dl.CL_LOCKED, S_V=vv, S_WEXT=w)
    loads = []
    for _ in range(300):
        w_prev = coupled[dl.S_WE]
        dl.driveline_step(coupled, vp, 120.0, DT, 0, dl.K_COUPLED, 0.0, 0.0)
        dl.driveline_step(malpha, vp, 0.0, DT, 0, dl.K_VEH_MALPHA, 0.0, coupled[dl.S_WE])
        loads.append((coupled[dl.S_TCL], malpha[dl.S_TCL]))
        assert coupled[dl.S_WE] > w_prev
    tc, tm = np.array(loads[100:]).T
    np.testing.assert_allclose(tm, tc, rtol=0.02)
    assert malpha[dl.S_V] == pytest.approx(coupled[dl.S_V], rel=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    gear=st.integers(0, 6),
    clpos=st.floats(0.0, 1.0),
    brake=st.floats(0.0, 1.0),
    t_eng=st.floats(-60.0, 400.0),
    rpm=st.floats(0.0, 5000.0),
    kmh=st.floats(0.0, 160.0),
    method=st.sampled_from([0, 1]),
)
def test_driveline_invariants(gear, clpos, brake, t_eng, rpm, kmh, method):
    """Whatever the inputs: finite, no reverse rotation or motion, locked means equal speeds,
    the clutch never carries more than its static capacity."""
    vp = veh.pack(veh.vehicle("car-1600"), 0.18)
    ds = state(
        S_WE=rpm * RPM, S_V=kmh / 3.6, S_GEAR=gear, S_CLPOS=clpos, S_BRAKE=brake, S_CLST=dl.CL_SLIP
    )
    cap = clpos * 550.0
    for _ in range(200):
        dl.driveline_step(ds, vp, t_eng, DT, method, dl.K_COUPLED, 0.0, 0.0)
        assert np.all(np.isfinite(ds))
        assert ds[dl.S_WE] >= 0.0 and ds[dl.S_V] >= 0.0
        assert abs(ds[dl.S_TCL]) <= cap + 1e-9
        if gear > 0 and ds[dl.S_CLST] == dl.CL_LOCKED:
            w_in = ds[dl.S_V] * dl.gear_ratio(vp, gear) / 0.316
            assert ds[dl.S_WE] == pytest.approx(w_in, rel=1e-9, abs=1e-9)
