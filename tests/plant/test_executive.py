"""The executive Plant: idle, start, bench modes, coupling parts, determinism, bad input."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from plant import signals
from plant.errors import ConfigError, PlantError, SignalError, UnknownNameError
from plant.executive import Plant, PlantState


@pytest.fixture(scope="module")
def idle_plant():
    return Plant(noise=False)


def test_default_state_idles_in_the_plausible_band(idle_plant):
    pl = idle_plant
    pl.reset()
    m = pl.step(1000)
    assert 750.0 <= m["speed_rpm"] <= 850.0
    assert m["vehicle_kmh"] == 0.0 and m["gear"] == 0.0
    assert pl.dyno_mode == "off" and not pl.safe
    assert m["time_s"] == pytest.approx(1.0)
    # every measured key is a signal name (plus time_s)
    assert set(m) - {"time_s"} <= set(signals.BY_NAME)
    assert {"torque_nm", "nox_g_h", "soot_g_h", "t_exh_c", "lambda", "clutch"} <= set(m)


def test_engine_starts_from_zero_with_the_starter_and_idles_under_load(idle_plant):
    pl = idle_plant
    pl.reset("off")
    assert pl.speed_rpm == 0.0
    pl.step(1000)
    assert pl.speed_rpm == 0.0  # no start request: stays stopped
    pl.start_engine()
    speeds = []
    for _ in range(300):
        pl.step(10)
        speeds.append(pl.speed_rpm)
    assert max(speeds[:20]) > 300.0  # cranked and fired within 0.2 s
    assert not pl.ecu_status["starter"]
    assert 750.0 <= pl.speed_rpm <= 850.0
    # load step at idle: the PID recovers the set-point
    pl.set_inputs(dyno_mode="torque", dyno_value=25.0)
    dip = min(pl.step(10)["speed_rpm"] for _ in range(100))
    pl.step(3000)
    assert dip < pl.calibration.IdleSpd_Set - 5.0
    assert abs(pl.speed_rpm - pl.calibration.IdleSpd_Set) < 5.0
    assert pl.truth()["torque_nm"] == pytest.approx(25.0, abs=1.0)


def test_n_alpha_holds_speed_and_follows_torque_demand(idle_plant):
    pl = idle_plant
    pl.reset()
    pl.set_inputs(dyno_mode="speed", dyno_value=2200.0, torque_demand_nm=180.0)
    pl.step(6000)
    t = pl.truth()
    assert t["speed_rpm"] == pytest.approx(2200.0, abs=1e-6)
    assert t["torque_nm"] == pytest.approx(180.0, abs=2.0)
    pl.set_inputs(torque_demand_nm=60.0)
    pl.step(3000)
    t2 = pl.truth()
    assert t2["speed_rpm"] == pytest.approx(2200.0, abs=1e-6)
    assert t2["torque_nm"] == pytest.approx(60.0, abs=2.0)
    assert t2["fuel_kg_h"] < t["fuel_kg_h"]


def test_pedal_source_and_speed_governor(idle_plant):
    pl = idle_plant
    pl.reset()
    pl.set_inputs(pedal_pct=100.0)  # free engine in neutral: the governor limits the speed
    pl.step(5000)
    gov = pl.calibration.SpdLim_Max
    assert gov < pl.speed_rpm < gov + pl.calibration.SpdLim_Droop
    assert pl.ecu_status["limiter"] == "governor"


def test_euler_and_rk4_agree():
    res = {}
    for method in ("euler", "rk4"):
        pl = Plant(method=method, noise=False)
        pl.set_inputs(dyno_mode="torque", dyno_value=80.0, pedal_pct=40.0)
        pl.step(3000)
        res[method] = pl.truth()
    for k in ("speed_rpm", "torque_nm", "p_boost_bar", "nox_g_h", "turbo_krpm"):
        assert res["euler"][k] == pytest.approx(res["rk4"][k], rel=2e-3), k


def test_determinism_same_seed_identical_and_seeds_differ():
    def trace(seed):
        pl = Plant(seed=seed)
        pl.set_inputs(dyno_mode="speed", dyno_value=1800.0, torque_demand_nm=90.0)
        rows = [pl.step(50) for _ in range(40)]
        return rows, pl.truth()

    a, ta = trace(7)
    b, tb = trace(7)
    c, tc = trace(8)
    assert a == b
    assert ta == tb == tc  # the truth does not depend on the seed
    diff = [k for k in a[-1] if a[-1][k] != c[-1][k]]
    assert {"torque_nm", "nox_g_h", "p_boost_bar"} <= set(diff)
    # noise is a function of the simulated time only, not of how often it is read
    pl = Plant(seed=7)
    pl.set_inputs(dyno_mode="speed", dyno_value=1800.0, torque_demand_nm=90.0)
    pl.step(2000)
    assert pl.measured() == pl.measured() == a[-1]


def test_noise_has_the_documented_size():
    pl = Plant(seed=3)
    pl.set_inputs(dyno_mode="speed", dyno_value=2000.0, torque_demand_nm=100.0)
    pl.step(5000)
    err = []
    for _ in range(400):
        m = pl.step(1)
        err.append(m["torque_nm"] - pl.truth()["torque_nm"])
    from plant.models.engine import NOISE_STD

    a, r = NOISE_STD["torque_nm"]
    assert np.std(err) == pytest.approx(a + r * 100.0, rel=0.25)
    assert abs(np.mean(err)) < 0.3 * np.std(err)


def test_snapshot_reset_restores_exactly(idle_plant):
    pl = Plant(seed=1)
    pl.set_inputs(vehicle_speed_demand_kmh=30.0)
    pl.step(4000)
    snap = pl.snapshot()
    assert isinstance(copy.deepcopy(snap), PlantState)
    after = [pl.step(100) for _ in range(10)]
    pl.reset(snap)
    again = [pl.step(100) for _ in range(10)]
    assert after == again
    with pytest.raises(ConfigError, match="snapshot"):
        idle_plant.reset(Plant(part="vehicle").snapshot())
    with pytest.raises(ConfigError):
        pl.reset(42)


def test_nan_refused_naming_the_signal(idle_plant):
    pl = idle_plant
    pl.reset()
    for kw, name in (
        ({"torque_demand_nm": math.nan}, "torque_demand_nm"),
        ({"pedal_pct": math.inf}, "pedal_pct"),
        ({"dyno_value": float("nan")}, "dyno_value"),
        ({"overrides": {"soi_deg": math.nan}}, "soi_deg"),
    ):
        with pytest.raises(SignalError) as exc:
            pl.set_inputs(**kw)
        assert exc.value.signal == name
        assert name in str(exc.value)
    # nothing was half-applied
    assert pl.ecu_status["overrides"] == {}


def test_unknown_override_lists_valid_names(idle_plant):
    with pytest.raises(SignalError) as exc:
        idle_plant.set_inputs(overrides={"boost_bar": 2.0})
    for f in signals.FACTORS:
        assert f in str(exc.value)
    with pytest.raises(SignalError):
        idle_plant.set_inputs(clear_overrides=["nope"])
    with pytest.raises(UnknownNameError, match="speed"):
        idle_plant.set_inputs(dyno_mode="brake")


def test_clamping_is_reported(idle_plant):
    pl = idle_plant
    pl.reset()
    out = pl.set_inputs(pedal_pct=140.0, overrides={"vgt_pct": 5.0, "rail_bar": 1200.0})
    assert out == {"clamped": ["pedal_pct", "vgt_pct"]}
    m = pl.step(20)
    assert m["pedal_pct"] == 100.0
    assert m["vgt_pct"] == pl.limits["vgt_pct"][0]
    assert pl.set_inputs(dyno_mode="speed", dyno_value=1e6)["clamped"] == ["speed_rpm"]
    assert pl.set_inputs(pedal_pct=10.0) == {"clamped": []}


@pytest.mark.parametrize(
    ("kw", "err"),
    [
        ({"model": "v8-5.0"}, UnknownNameError),
        ({"part": "gearbox"}, UnknownNameError),
        ({"method": "rk45"}, UnknownNameError),
        ({"dt_s": 0.02}, ConfigError),
        ({"ecu_period_s": 0.0105}, ConfigError),
        ({"seed": -1}, ConfigError),
    ],
)
def test_bad_construction(kw, err):
    with pytest.raises(err) as exc:
        Plant(**kw)
    if err is UnknownNameError and "model" in kw:
        assert "pc-2.0" in str(exc.value) and "hd-12.7" in str(exc.value)


def test_step_argument_checked(idle_plant):
    with pytest.raises(ConfigError):
        idle_plant.step(-1)
    with pytest.raises(ConfigError):
        idle_plant.step(1.5)  # type: ignore[arg-type]


def test_safe_state_ramps_fuel_holds_speed_then_idles_latched():
    pl = Plant(noise=False)
    pl.set_inputs(
        dyno_mode="speed", dyno_value=2500.0, torque_demand_nm=150.0, overrides={"soi_deg": 6.0}
    )
    pl.step(4000)
    f0 = pl.truth()["fuel_mg"]
    pl.enter_safe_state(fuel_ramp_s=0.5)
    assert pl.safe
    pl.step(250)
    assert 0.2 * f0 < pl.truth()["fuel_mg"] < 0.8 * f0  # ramping
    assert pl.speed_rpm == pytest.approx(2500.0, abs=1.0)  # held during the ramp
    pl.step(300)
    assert pl.truth()["fuel_mg"] == 0.0
    out = pl.set_inputs(torque_demand_nm=200.0, dyno_value=3000.0)
    assert set(out["ignored"]) == {"torque_demand_nm", "dyno_value"}
    pl.step(3000)
    assert pl.speed_rpm == pytest.approx(pl.calibration.IdleSpd_Set, abs=1.0)
    assert pl.ecu_status["overrides"] == {}
    assert pl.truth()["fuel_mg"] == 0.0  # latched
    pl.clear_safe_state()
    assert not pl.safe and pl.dyno_mode == "off"
    pl.step(2000)  # the idle controller takes over the free engine
    assert pl.speed_rpm == pytest.approx(pl.calibration.IdleSpd_Set, abs=5.0)
    assert pl.truth()["fuel_mg"] > 0.0
    pl.set_inputs(dyno_mode="speed", dyno_value=1500.0, torque_demand_nm=40.0)
    pl.step(3000)
    assert pl.truth()["torque_nm"] == pytest.approx(40.0, abs=2.0)


def _ramp(i_ms: int, v: float, t_ramp_s: float = 3.0) -> float:
    return min(v, v * i_ms / (1000.0 * t_ramp_s))


def test_malpha_split_matches_single_process_vehicle_load():
    """M-alpha coupling: the vehicle part fed with the engine part's speed returns the load
    torque; engine and vehicle parts exchanged every 1 ms drive off like the combined plant."""
    both = Plant(noise=False)
    veh = Plant(part="vehicle", noise=False)
    eng = Plant(part="engine", noise=False)
    me = eng.truth()
    for i in range(10000):
        vd = _ramp(i, 20.0)
        both.set_inputs(vehicle_speed_demand_kmh=vd)
        tb = both.step(1)
        veh.set_inputs(
            dyno_mode="vehicle", engine_speed_rpm=me["speed_rpm"], vehicle_speed_demand_kmh=vd
        )
        mv = veh.step(1)
        eng.set_inputs(dyno_mode="vehicle", dyno_value=mv["torque_nm"], pedal_pct=mv["pedal_pct"])
        me = eng.step(1)
    assert set(mv) == {
        "speed_rpm",
        "torque_nm",
        "pedal_pct",
        "vehicle_kmh",
        "gear",
        "clutch",
        "brake_pct",
        "time_s",
    }
    assert mv["vehicle_kmh"] == pytest.approx(20.0, abs=0.7)
    assert tb["vehicle_kmh"] == pytest.approx(mv["vehicle_kmh"], abs=0.7)
    assert mv["gear"] == tb["gear"]
    # cruising: the load torque the dyno applies equals what the engine delivers
    assert mv["torque_nm"] == pytest.approx(me["torque_nm"], abs=3.0)
    assert mv["torque_nm"] == pytest.approx(tb["torque_nm"], abs=3.0)


def test_n_alpha_split_vehicle_part_gives_speed_setpoint():
    veh = Plant(part="vehicle", noise=False)
    eng = Plant(part="engine", noise=False)
    me = eng.truth()
    for i in range(1000):
        veh.set_inputs(
            dyno_mode="speed",
            engine_torque_nm=me["torque_nm"],
            vehicle_speed_demand_kmh=_ramp(10 * i, 15.0),
        )
        mv = veh.step(10)
        eng.set_inputs(dyno_mode="speed", dyno_value=mv["speed_rpm"], pedal_pct=mv["pedal_pct"])
        me = eng.step(10)
    assert mv["vehicle_kmh"] == pytest.approx(15.0, abs=0.5)
    assert me["speed_rpm"] == pytest.approx(mv["speed_rpm"], abs=20.0)
    assert mv["gear"] >= 1


def test_vehicle_part_has_no_engine_to_start():
    with pytest.raises(PlantError):
        Plant(part="vehicle").start_engine()


def test_hd_preset_runs_on_the_dyno():
    pl = Plant("hd-12.7", noise=False)
    assert 500 < pl.speed_rpm < 700
    pl.set_inputs(dyno_mode="speed", dyno_value=1500.0, torque_demand_nm=1200.0)
    pl.step(5000)
    assert pl.truth()["torque_nm"] == pytest.approx(1200.0, rel=0.02)


def test_inputs_a_part_cannot_use_are_reported_as_ignored():
    eng = Plant(part="engine", noise=False)
    out = eng.set_inputs(
        vehicle_speed_demand_kmh=50.0, engine_speed_rpm=900.0, torque_demand_nm=20.0
    )
    assert out["ignored"] == ["vehicle_speed_demand_kmh", "engine_speed_rpm"]
    veh = Plant(part="vehicle", noise=False)
    out = veh.set_inputs(torque_demand_nm=20.0, overrides={"soi_deg": 3.0}, engine_speed_rpm=900.0)
    assert out["ignored"] == ["torque_demand_nm", "overrides"]
    assert veh.step(10)["speed_rpm"] == pytest.approx(pl_idle(veh), abs=1e-9)


def pl_idle(pl: Plant) -> float:
    return pl.calibration.IdleSpd_Set


def test_stall_under_excess_load_stays_stopped_with_ambient_manifolds():
    pl = Plant(noise=False)
    pl.set_inputs(dyno_mode="torque", dyno_value=300.0)  # far above what idle can hold
    pl.step(3000)
    assert pl.speed_rpm == 0.0
    pl.set_inputs(dyno_value=0.0)
    pl.step(20000)
    t = pl.truth()
    assert t["speed_rpm"] == 0.0 and t["fuel_mg"] == 0.0  # a stalled engine stays stopped
    assert t["p_exh_bar"] == pytest.approx(1.0, abs=0.1)
    assert t["p_boost_bar"] == pytest.approx(1.0, abs=0.1)
    pl.start_engine()
    pl.step(3000)
    assert pl.speed_rpm == pytest.approx(pl.calibration.IdleSpd_Set, abs=10.0)
