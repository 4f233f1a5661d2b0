"""The aviation diesel plant: the seed experiment's figures, governor, idle PID, safe state."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from plant.ecu.aero import MODE_CRANK, MODE_IDLE_PID, MODE_OFF, MODE_PILOT, AeroEcuParams
from plant.errors import ConfigError
from plant.family import get_plant
from plant.models.aero.params import AeroParams
from plant.models.aero.plant import AeroDieselPlant
from plant.models.aero.steady import steady_state
from plant.scenario import find_scenario, load_file, run_scenario


@pytest.fixture(scope="module")
def plant() -> AeroDieselPlant:
    return get_plant("aero-diesel")


@pytest.fixture(scope="module")
def srs(plant):
    """The headline scenario, run once (mode A)."""
    return run_scenario(load_file(find_scenario("start-run-stop", "aero-diesel")), plant)


def _at(trace, t):
    return trace.iloc[int(np.argmin(np.abs(trace["time_s"].to_numpy() - t)))]


def _window(trace, t0, t1):
    t = trace["time_s"]
    return trace[(t >= t0 - 1e-9) & (t < t1 - 1e-9)]


def test_every_checkpoint_of_the_scenario_passes(srs):
    failed = [c.check.name for c in srs.checks if not c.passed]
    assert failed == []
    assert len(srs.checks) >= 25


def test_start_figures(srs):
    tr = srs.trace
    n = tr["speed_rpm"].to_numpy()
    t = tr["time_s"].to_numpy()
    assert np.all(n[t < 0.5] == 0.0) and np.all(tr["rack_pct"][t < 0.5] == 0.0)
    t150 = t[np.argmax(n > 150.0)]
    assert t150 == pytest.approx(0.69, abs=0.02)  # ref 0.69 s
    # the rack is 0 while cranking, the PID acts from the next task: saturated full rack
    assert np.all(tr["rack_pct"][t < t150] == 0.0)
    assert _at(tr, t150 + 0.01)["rack_pct"] == 100.0
    assert _at(tr, t150 + 0.01)["ecu_mode"] == MODE_IDLE_PID
    assert _at(tr, 0.6)["ecu_mode"] == MODE_CRANK and _at(tr, 0.2)["ecu_mode"] == MODE_OFF
    assert _at(tr, 0.6)["starter_on"] == 1.0 and _at(tr, 1.5)["starter_on"] == 0.0
    idle = _window(tr, 2.5, 3.0)
    assert idle["speed_rpm"].mean() == pytest.approx(800.0, abs=10.0)
    assert idle["rack_pct"].mean() == pytest.approx(14.8, abs=1.0)
    assert _window(tr, 0.5, 3.0)["speed_rpm"].max() <= 900.0


def test_governed_phase_figures(srs):
    tr = srs.trace
    gov = _window(tr, 3.0, 6.5)
    i = int(np.argmax(gov["speed_rpm"].to_numpy()))
    assert gov["speed_rpm"].iloc[i] == pytest.approx(2260.0, abs=30.0)  # ref 2260 rpm
    assert gov["time_s"].iloc[i] == pytest.approx(4.88, abs=0.15)  # ref 4.88 s
    hold = _window(tr, 5.5, 6.0)
    assert hold["speed_rpm"].mean() == pytest.approx(2200.0, abs=10.0)
    assert hold["prop_pitch_deg"].iloc[-1] == pytest.approx(18.0, abs=0.5)
    assert (hold["rack_pct"] == 100.0).all() and (hold["ecu_mode"] == MODE_PILOT).all()
    # the governor leaves the fine stop when the set speed is reached (ref 4.69 s)
    t = tr["time_s"].to_numpy()
    left = t[np.argmax(tr["prop_pitch_deg"].to_numpy() > 12.0)]
    assert left == pytest.approx(4.69, abs=0.1)


def test_return_to_idle_and_shutdown(srs):
    tr = srs.trace
    back = _window(tr, 6.0, 12.0)
    assert back["speed_rpm"].min() >= 700.0
    assert _window(tr, 10.0, 12.0)["speed_rpm"].mean() == pytest.approx(800.0, abs=10.0)
    assert (_window(tr, 9.0, 12.0)["ecu_mode"] == MODE_IDLE_PID).all()
    off = _window(tr, 12.01, 18.0)
    assert (off["rack_pct"] == 0.0).all() and (off["ecu_mode"] == MODE_OFF).all()
    run_down = _window(tr, 12.1, 18.0)["speed_rpm"].to_numpy()
    assert np.all(np.diff(run_down) <= 0.0) and run_down.min() == 0.0
    t_stop = _window(tr, 12.0, 18.0).query("speed_rpm <= 0.0")["time_s"].iloc[0]
    assert t_stop == pytest.approx(16.2, abs=0.5)  # ref 16.2 s
    assert (tr["speed_rpm"] >= 0.0).all() and (tr["prop_speed_rpm"] >= 0.0).all()


def test_bumpless_handovers_and_small_thermal_drift(srs):
    tr = srs.trace
    for t0, t1 in ((3.0, 3.6), (6.5, 9.5)):
        assert np.abs(np.diff(_window(tr, t0, t1)["rack_pct"].to_numpy())).max() <= 2.0
    for col in ("oil_t_c", "t_fuel_c", *(f"cht{k}_c" for k in range(1, 7))):
        assert tr[col].max() - tr[col].min() < 10.0, col


@pytest.mark.parametrize("mode", ["A", "B"])
def test_cranking_plateau_with_fuel_inhibited(plant, mode):
    sc = load_file(find_scenario("crank", "aero-diesel"))
    res = run_scenario(dataclasses.replace(sc, parameters={"starter_mode": mode}), plant)
    assert res.passed, [c.check.name for c in res.checks if not c.passed]
    plateau = _window(res.trace, 2.5, 3.0)["speed_rpm"]
    assert plateau.min() >= 245.0 and plateau.max() <= 255.0


def test_mode_b_start(plant):
    sc = load_file(find_scenario("start-run-stop", "aero-diesel"))
    res = run_scenario(dataclasses.replace(sc, parameters={"starter_mode": "B"}), plant)
    t = res.trace["time_s"].to_numpy()
    t150 = t[np.argmax(res.trace["speed_rpm"].to_numpy() > 150.0)]
    assert t150 == pytest.approx(0.84, abs=0.05)  # ref mode B: 150 rpm at 0.84 s
    assert res.passed, [c.check.name for c in res.checks if not c.passed]


def test_rigid_shaft_gives_the_same_figures(plant):
    sc = load_file(find_scenario("start-run-stop", "aero-diesel"))
    res = run_scenario(dataclasses.replace(sc, parameters={"rigid_shaft": 1}), plant)
    assert res.passed, [c.check.name for c in res.checks if not c.passed]
    assert (res.trace["speed_rpm"] == res.trace["prop_speed_rpm"]).all()


def test_steady_rated_and_idle_figures():
    r = steady_state()
    assert r["speed_rpm"] == 2200.0 and r["governed"] == 1.0
    assert r["torque_nm"] == pytest.approx(749.0, abs=5.0)
    assert r["power_kw"] == pytest.approx(172.5, abs=2.0)
    assert r["fuel_kg_h"] == pytest.approx(35.6, abs=0.5)
    assert r["p_boost_bar"] == pytest.approx(3.05, abs=0.05)
    assert r["prop_pitch_deg"] == pytest.approx(18.0, abs=0.5)
    assert r["cht1_c"] == pytest.approx(200.0, abs=15.0)  # steady CHT at rated
    idle = steady_state({"fuel_cmd_pct": 0.0, "oil_t_c": 90.0})
    assert idle["speed_rpm"] == 800.0 and idle["ecu_mode"] == MODE_IDLE_PID
    assert idle["rack_pct"] == pytest.approx(14.8, abs=1.0)
    assert idle["oil_p_bar"] == pytest.approx(1.9, abs=0.1)
    with pytest.raises(ConfigError, match="unknown input"):
        steady_state({"speed_rpm": 1000.0})


def test_steady_power_over_altitude_is_flat_rated():
    power = [steady_state({"altitude_m": h})["power_kw"] for h in (0, 1000, 2000, 3000)]
    assert power == pytest.approx([power[0]] * 4)
    p5000 = steady_state({"altitude_m": 5000.0})
    assert p5000["power_kw"] == pytest.approx(0.857 * 827.6 * 230.38 / 1000 - 18.2, abs=2.0)
    assert p5000["speed_rpm"] == 2200.0 and p5000["prop_pitch_deg"] > 20.0


@pytest.mark.parametrize("altitude_m", [0.0, 3048.0, 6000.0])
@pytest.mark.parametrize("lever", [85.0, 100.0])
def test_governor_holds_its_speed_over_throttle_and_altitude(plant, altitude_m, lever):
    plant.reset(engine_running=1)
    plant.set({"altitude_m": altitude_m, "fuel_cmd_pct": lever, "prop_speed_set_rpm": 2200.0})
    plant.step(8.0)
    samples = []
    for _ in range(50):
        plant.step(0.01)
        samples.append(plant.get(["speed_rpm", "prop_pitch_deg"]))
    n = np.array([s["speed_rpm"] for s in samples])
    ss = steady_state({"altitude_m": altitude_m, "fuel_cmd_pct": lever})
    assert ss["governed"] == 1.0
    assert np.abs(n - 2200.0).max() < 5.0
    assert samples[-1]["prop_pitch_deg"] == pytest.approx(ss["prop_pitch_deg"], abs=0.3)
    plant.reset(engine_running=0)


def test_below_the_set_speed_the_pitch_stays_fine(plant):
    plant.reset(engine_running=1)
    plant.set({"fuel_cmd_pct": 55.0})
    plant.step(6.0)
    out = plant.get(["speed_rpm", "prop_pitch_deg", "ecu_mode"])
    ss = steady_state({"fuel_cmd_pct": 55.0})
    assert ss["governed"] == 0.0 and out["prop_pitch_deg"] == 12.0
    assert out["speed_rpm"] == pytest.approx(ss["speed_rpm"], abs=5.0)
    assert out["ecu_mode"] == MODE_PILOT
    plant.reset(engine_running=0)


def _overshoot_after_fuel_cut(ecu_params: AeroEcuParams) -> float:
    p = AeroDieselPlant(ecu_params=ecu_params)
    p.reset(engine_running=1)
    p.set({"fuel_cutoff": 1})  # 1.5 s: the engine sags, the idle PID saturates at full rack
    p.step(1.5)
    assert p.get(["rack_pct"])["rack_pct"] == 100.0
    p.set({"fuel_cutoff": 0})
    peak = 0.0
    for _ in range(400):
        p.step(0.01)
        peak = max(peak, p.get(["speed_rpm"])["speed_rpm"])
    assert p.get(["speed_rpm"])["speed_rpm"] == pytest.approx(800.0, abs=2.0)
    return peak - 800.0


def test_idle_pid_anti_windup_limits_the_overshoot_after_a_long_saturation():
    assert _overshoot_after_fuel_cut(AeroEcuParams()) < 50.0
    # without back-calculation (huge tracking time) the integrator winds up: big overshoot
    assert _overshoot_after_fuel_cut(AeroEcuParams(tt_s=1e6)) > 200.0


def test_overspeed_fuel_limiter():
    # a governor stuck on the fine stop: the limiter caps the runaway
    stuck = dataclasses.replace(AeroParams(), gov_ki=0.0, gov_kp=0.0)
    p = AeroDieselPlant(stuck)
    p.reset(engine_running=1)
    p.set({"fuel_cmd_pct": 100.0, "prop_speed_set_rpm": 2400.0})
    p.step(8.0)
    out = p.get(["speed_rpm", "rack_pct"])
    assert 2350.0 < out["speed_rpm"] < 2600.0 and out["rack_pct"] < 100.0
    assert p.ecu_status["fuel_limited"] == 1.0


def test_safe_state_cuts_fuel_fines_the_pitch_and_ignores_demands():
    p = AeroDieselPlant()
    p.reset(engine_running=1)
    p.set({"fuel_cmd_pct": 100.0})
    p.step(5.0)
    assert p.get(["prop_pitch_deg"])["prop_pitch_deg"] > 15.0
    p.safe_state()
    rep = p.set({"fuel_cmd_pct": 100.0, "engine_on": 1, "altitude_m": 100.0})
    assert rep.ignored == ["fuel_cmd_pct", "engine_on"]
    p.step(0.5)
    out = p.get(["rack_pct", "fuel_mg", "prop_pitch_deg", "ecu_mode"])
    assert out["rack_pct"] == 0.0 and out["fuel_mg"] < 0.01
    assert out["prop_pitch_deg"] == 12.0 and out["ecu_mode"] == MODE_OFF
    p.step(8.0)
    assert p.get(["speed_rpm"])["speed_rpm"] == 0.0
    p.clear_safe_state()
    assert not p.safe and p.get(["engine_on", "fuel_cmd_pct"]) == {
        "engine_on": 0.0,
        "fuel_cmd_pct": 0.0,
    }
    p.set({"engine_on": 1})  # a new edge at rest restarts
    p.step(3.0)
    assert p.get(["speed_rpm"])["speed_rpm"] == pytest.approx(800.0, abs=20.0)


def test_external_ecu_drives_the_rack():
    p = AeroDieselPlant()
    p.reset(engine_running=1)
    p.set({"ecu_external": 1, "rack_ext_pct": 30.0})
    p.step(0.05)
    assert p.get(["rack_pct"])["rack_pct"] == 30.0
    p.step(5.0)
    assert p.get(["speed_rpm"])["speed_rpm"] > 1000.0  # 30 % rack: well above idle


def test_lockstep_runs_are_bit_identical_and_snapshots_restore():
    a, b = AeroDieselPlant(), AeroDieselPlant()
    for p in (a, b):
        p.set({"engine_on": 1})
        p.step(2.0)
    snap = a.snapshot()
    a.set({"fuel_cmd_pct": 80.0})
    b.set({"fuel_cmd_pct": 80.0})
    a.step(1.5)
    b.step(1.5)
    assert a.get() == b.get()
    after = a.get()
    a.restore(snap)
    assert a.time_s == pytest.approx(2.0)
    a.set({"fuel_cmd_pct": 80.0})
    a.step(1.5)
    assert a.get() == after


def test_reset_parameters_and_errors():
    p = AeroDieselPlant()
    p.reset(engine_running=1, t_start_c=30.0)
    assert p.time_s == 0.0 and p.get(["engine_running"]) == {"engine_running": 1.0}
    assert p.get(["speed_rpm"])["speed_rpm"] == pytest.approx(800.0, abs=5.0)
    assert p.get(["oil_t_c"])["oil_t_c"] == pytest.approx(30.0, abs=5.0)
    p.reset(engine_running=0)
    assert p.get(["speed_rpm", "oil_t_c"]) == {"speed_rpm": 0.0, "oil_t_c": 30.0}
    p.reset(starter_mode="B")
    assert p.get(["starter_mode"]) == {"starter_mode": 1.0}
    with pytest.raises(ConfigError, match="dt_s"):
        AeroDieselPlant(dt_s=0.01)
    with pytest.raises(ConfigError, match="multiple"):
        AeroDieselPlant(dt_s=0.0003)
    with pytest.raises(ConfigError, match="aero-diesel"):
        get_plant("aero-diesel", params="nonsense")


def test_idle_load_step_is_rejected_by_the_idle_pid(plant):
    res = run_scenario(load_file(find_scenario("idle-load-step", "aero-diesel")), plant)
    assert res.passed, [c.check.name for c in res.checks if not c.passed]
    values = {c.check.name: c.value for c in res.checks}
    assert 740.0 < values["speed dip"] < 795.0  # the load pulls the speed down ...
    assert values["settling time"] < 3.0  # ... the integral action brings it back
    tr = res.trace
    loaded = _window(tr, 3.5, 4.0)
    assert loaded["load_torque_nm"].eq(60.0).all()
    # the rack carries the load: 60 N m more at 800 rpm is about 60 / (6 * 1.533 * 0.9) % more
    assert loaded["rack_pct"].mean() - _window(tr, 0.5, 1.0)["rack_pct"].mean() == pytest.approx(
        60.0 / (6 * 1.5326 * 0.9), rel=0.05
    )


def test_snapshot_carries_the_reset_parameters():
    p = AeroDieselPlant()
    p.reset(starter_mode="B")
    snap = p.snapshot()
    p.reset(starter_mode="A")
    p.restore(snap)
    assert p.get(["starter_mode"]) == {"starter_mode": 1.0}
    p.set({"engine_on": 1})
    p.step(0.25)
    # mode B (torque line) is slower than mode A: ~120 rpm against ~180 rpm after 0.25 s
    assert p.get(["speed_rpm"])["speed_rpm"] < 140.0


def test_a_calibration_beyond_a_labels_limits_is_refused_on_load(tmp_path):
    """An exported gain set is checked against the labels' physical limits when the ECU
    loads it (as the car diesel's labels are): a slipped exponent names label and limits."""
    from plant.ecu.aero import LABEL_LIMITS, LABELS
    from plant.ecu.caldata import CalibrationData, Label
    from plant.errors import ConfigError
    from plant.models.aero.plant import AeroDieselPlant

    assert set(LABEL_LIMITS) == set(LABELS)
    good = CalibrationData([Label("AeroIdle_Kp", "value", 0.6), Label("AeroIdle_Ki", "value", 0.8)])
    assert AeroDieselPlant(calibration=good).ecu_params.kp == 0.6
    bad = CalibrationData([Label("AeroIdle_Kp", "value", 6e3)])
    with pytest.raises(ConfigError, match=r"'AeroIdle_Kp': 6000.0 is outside its limits 0\.\.10"):
        AeroDieselPlant(calibration=bad)
