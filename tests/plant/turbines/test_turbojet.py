"""Turbojet (reference turbojet_001): design point, operating line, every min-max loop, E2-E6."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from plant.errors import ConfigError, PlantError, SignalError
from plant.turbojet import model as m
from plant.turbojet.ecu import LOOP_ACC, LOOP_DEC, LOOP_NMAX, LOOP_PLA, TurbojetEcuSettings
from plant.turbojet.experiments import (
    FLIGHT_MANOEUVRE,
    SLS_PLA_STEP,
    FlightProfile,
    run_loop,
)
from plant.turbojet.plant import TurbojetConfig, TurbojetPlant
from plant.turbojet.scenarios import run_scenario
from plant.turbojet.steady import trim


@pytest.fixture(scope="module")
def params() -> np.ndarray:
    return m.make_params()


@pytest.fixture(scope="module")
def step_trace():
    return run_loop(SLS_PLA_STEP)


def test_design_closure_matches_the_reference():
    d = m.design_closure()
    assert d.t3 == pytest.approx(463.2, abs=0.1)
    assert d.p3 == pytest.approx(4.053e5, rel=1e-3)
    assert d.mdot_fuel == pytest.approx(0.1268, abs=1e-4)
    assert d.t5 == pytest.approx(1048.3, abs=0.1)
    assert d.pi_t == pytest.approx(1.913, abs=1e-3)
    assert d.p_n == pytest.approx(2.012e5, rel=1e-3)
    assert d.a_e * 1e4 == pytest.approx(232.1, abs=0.1)
    assert d.v_e == pytest.approx(586.0, abs=1.0)
    assert d.thrust_n == pytest.approx(3528.0, abs=2.0)


def test_isa_atmosphere():
    t0, p0 = m.isa(3000.0, 0.0)
    assert t0 == pytest.approx(268.65) and p0 == pytest.approx(70110.0, rel=2e-4)
    assert 210.0 / np.sqrt(1.4 * 287.0 * t0) == pytest.approx(0.639, abs=1e-3)


# E1: steady SLS operating line, +/-0.5 %
@pytest.mark.parametrize(
    ("n", "fuel", "tit", "cpr", "air", "thrust"),
    [
        (1.00, 0.1268, 1200, 4.000, 5.60, 3528),
        (0.90, 0.0835, 983, 3.133, 4.84, 2278),
        (0.80, 0.0594, 861, 2.543, 4.11, 1500),
        (0.70, 0.0442, 790, 2.106, 3.40, 982),
        (0.60, 0.0340, 753, 1.773, 2.73, 628),
        (0.535, 0.0290, 745, 1.600, None, 459),
    ],
)
def test_steady_operating_line(params, n, fuel, tit, cpr, air, thrust):
    o = trim(params, n_rpm=n * 30000.0).outputs
    rel = 0.005
    assert o["fuel_kg_s"] == pytest.approx(fuel, rel=rel)
    assert o["tit_c"] + 273.15 == pytest.approx(tit, rel=rel)
    assert o["cpr"] == pytest.approx(cpr, rel=rel)
    if air is not None:
        assert o["airflow_kg_s"] == pytest.approx(air, rel=rel)
    assert o["thrust_kn"] * 1e3 == pytest.approx(thrust, rel=rel)
    assert o["surge_flag"] == 0.0


def test_steady_at_altitude(params):
    o = trim(params, n_rpm=30127.0, altitude_m=3000.0, mach=0.639).outputs
    assert o["fuel_kg_s"] == pytest.approx(0.1130, rel=0.005)
    assert o["tit_c"] + 273.15 == pytest.approx(1210.0, rel=0.005)
    assert o["cpr"] == pytest.approx(4.00, rel=0.005)
    assert o["thrust_kn"] * 1e3 == pytest.approx(2550.0, rel=0.005)
    # trimming on CPR finds the same point
    o2 = trim(params, cpr=o["cpr"], altitude_m=3000.0, mach=0.639).outputs
    assert o2["n_rpm"] == pytest.approx(30127.0, rel=1e-3)


def test_pla_step_figures(step_trace):
    res = run_scenario("pla-step")
    bad = [c.line() for c in res.checks if not c.ok]
    assert not bad, bad


# every min-max loop takes over when it should
def test_acceleration_loop_limits_the_spool_up(step_trace):
    t, al = step_trace["time_s"], step_trace["active_loop"]
    sel = (t > 2.2) & (t < 6.0)
    assert np.mean(al[sel] == LOOP_ACC) > 0.8
    n = step_trace["n_pct"] / 100
    ndot = np.diff(n) / np.diff(t)
    assert ndot.max() <= 0.12 + 0.01


def test_deceleration_loop_limits_the_chop(step_trace):
    t, al = step_trace["time_s"], step_trace["active_loop"]
    sel = (t > 14.2) & (t < 16.5)
    assert np.mean(al[sel] == LOOP_DEC) > 0.8
    assert step_trace["fuel_cmd_kg_s"].min() >= 0.015


def test_speed_limiter_holds_n_max():
    es = TurbojetEcuSettings(n_max=0.95)
    tr = run_loop(SLS_PLA_STEP, ecu_settings=es)
    t, al, n = tr["time_s"], tr["active_loop"], tr["n_pct"] / 100
    held = (t > 8.0) & (t < 14.0)
    assert np.all(al[held] == LOOP_NMAX)
    assert n.max() <= 0.952
    assert n[held] == pytest.approx(0.95, abs=0.002)
    assert tr["cpr"][held].max() < 3.8  # the demand (4.0) is not reached


def test_pla_loop_holds_the_cpr_demand(step_trace):
    t, al = step_trace["time_s"], step_trace["active_loop"]
    held = (t > 10.0) & (t < 14.0)
    assert np.all(al[held] == LOOP_PLA)
    assert step_trace["cpr"][held] == pytest.approx(4.0, abs=0.01)


def test_flight_manoeuvre_figures():
    res = run_scenario("flight-manoeuvre")
    bad = [c.line() for c in res.checks if not c.ok]
    assert not bad, bad
    assert res.trace["surge_flag"].max() == 0.0


def test_emulated_hil_agrees_with_mil():
    res = run_scenario("flight-manoeuvre", emulate=True)
    bad = [c.line() for c in res.checks if not c.ok]
    assert not bad, bad
    f = res.figures
    # the emulated rig's I/O does change something
    assert f["mil_vs_mil-emulated-hil_n_pct_max"] > 0.05


def test_constant_pump_speed_changes_the_servo_by_the_droop_only():
    prof = dataclasses.replace(FLIGHT_MANOEUVRE, t_end_s=40.0)
    a = run_loop(prof)
    b = run_loop(prof, pump_const=True)
    assert np.max(np.abs(a["n_pct"] - b["n_pct"])) < 2.0
    fuel_rms = np.sqrt(np.mean((a["fuel_kg_s"] - b["fuel_kg_s"]) ** 2)) / 0.1268 * 100
    assert fuel_rms < 2.0
    # servo span 25..100 %: difference < 5 % of it; constant pump = lower angle at part speed
    d = a["servo_pct"] - b["servo_pct"]
    assert np.max(np.abs(d)) < 0.05 * 75.0
    assert np.all(d[a["n_pct"] < 95.0] > 0.0)


def test_step_size_and_paper_step():
    prof = dataclasses.replace(SLS_PLA_STEP, t_end_s=18.0)
    ref = run_loop(prof, config=TurbojetConfig(step_s=0.0005))["n_pct"]
    one = run_loop(prof)["n_pct"]
    paper = run_loop(prof, config=TurbojetConfig(paper_step=True))["n_pct"]
    assert np.max(np.abs(one - ref)) <= 1.5
    assert np.max(np.abs(paper - ref)) <= 2.0


def test_too_large_a_step_raises_instead_of_returning_garbage():
    p = TurbojetPlant(TurbojetConfig(step_s=0.005))
    p.reset(p.trim(cpr=1.6))
    with pytest.raises(PlantError, match="unstable"):
        for _ in range(200):
            p.step(0.056, {"fuel_cmd_kg_s": 0.12})


def test_bad_input_is_refused():
    with pytest.raises(ConfigError, match="unknown turbojet parameter"):
        m.make_params(no_such=1.0)
    p = TurbojetPlant()
    with pytest.raises(SignalError, match="no input"):
        p.set_inputs({"throttle_pct": 3.0})
    with pytest.raises(ConfigError, match="ECU period"):
        TurbojetEcuSettings(period_s=5.0)
    with pytest.raises(Exception, match="CPR"):
        trim(m.make_params(), cpr=9.0)


def test_family_plant_closes_the_loop_and_takes_an_external_ecu():
    from plant.family import get_plant

    p = get_plant("turbojet")
    assert p.control_rate_hz == pytest.approx(1000.0 / 56.0)
    p.set({"pla_deg": 70.0})
    p.step(8.0)
    out = p.get(["cpr", "n_pct", "active_loop"])
    assert out["cpr"] == pytest.approx(4.0, abs=0.02)
    p.reset(ecu_internal=0)
    p.set({"ext_fuel_cmd_kg_s": 0.05})
    p.step(8.0)
    assert p.get(["fuel_cmd_kg_s"])["fuel_cmd_kg_s"] == 0.05
    assert p.get(["n_pct"])["n_pct"] > 70.0
    ss = p.steady_state({"pla_deg": 70.0})
    assert ss["cpr"] == pytest.approx(4.0, abs=1e-3)


def test_flight_profile_integrates_altitude():
    prof = FlightProfile(
        tas=((0.0, 100.0),), gamma=((0.0, 30.0),), pla=((0.0, 0.0),), alt0_m=0.0, t_end_s=10.0
    )
    s = prof.sample()
    assert s["alt"][-1] == pytest.approx(500.0, rel=1e-3)
