"""The plant family interface: signals, registry, and the contract every plant meets."""

from __future__ import annotations

import math
import sys

import pytest

from plant import family
from plant.errors import ConfigError, PlantError, SignalError, UnknownNameError
from plant.family import PlantModel, PlantSignal, get_plant, list_plants, register_plant


# --------------------------------------------------------------------------- PlantSignal
def test_signal_validates_name_range_and_causality():
    s = PlantSignal("speed_rpm", "rpm", 0.0, 8000.0, "output", "Engine speed")
    assert s.clamp(9000.0) == 8000.0 and s.clamp(-1.0) == 0.0
    assert s.as_dict()["causality"] == "output"
    with pytest.raises(ConfigError, match="snake_case_unit"):
        PlantSignal("SpeedRpm", "rpm", 0, 1, "output")
    with pytest.raises(ConfigError, match="min <= max"):
        PlantSignal("speed_rpm", "rpm", 10, 1, "output")
    with pytest.raises(UnknownNameError, match="causality"):
        PlantSignal("speed_rpm", "rpm", 0, 1, "state")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="enumeration"):
        PlantSignal("mode", "-", 0, 5, "input", values=("a", "b"))


# --------------------------------------------------------------------------- registry
def test_registry_is_lazy_and_names_the_family(monkeypatch):
    monkeypatch.setattr(family, "_REGISTRY", dict(family._REGISTRY))
    register_plant("lazy-test", "plant_no_such_module_xyz:make", family="test")
    assert "lazy-test" in list_plants()
    assert "plant_no_such_module_xyz" not in sys.modules  # registering imports nothing
    with pytest.raises(PlantError, match="cannot import plant_no_such_module_xyz"):
        get_plant("lazy-test")
    with pytest.raises(UnknownNameError) as exc:
        get_plant("no-such-plant")
    assert "pc-2.0" in str(exc.value) and "hd-12.7" in str(exc.value)
    with pytest.raises(ConfigError, match="already registered"):
        register_plant("pc-2.0", "somewhere.else:make")
    with pytest.raises(ConfigError, match="module:factory"):
        register_plant("bad-target", "no_colon")


def test_listing_does_not_import_plant_modules():
    import subprocess

    code = (
        "import sys; from plant.family import list_plants; list_plants(); "
        "print(any(m in sys.modules for m in ('plant.diesel', 'plant.executive', 'numba')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# --------------------------------------------------------------------------- the contract
@pytest.fixture(scope="module", params=[*list_plants(), "flywheel (tests)"])
def any_plant(request) -> PlantModel:
    if request.param == "flywheel (tests)":  # a second family member, not registered
        from tests.plant.flywheel import Flywheel

        return Flywheel()
    return get_plant(request.param)


def test_contract(any_plant: PlantModel):
    p = any_plant
    sigs = p.signals()
    names = [s.name for s in sigs]
    assert len(names) == len(set(names)), "signal names must be unique"
    assert p.inputs() and p.outputs()
    assert p.model_rate_hz > 0 and p.control_rate_hz > 0
    ratio = p.model_rate_hz / p.control_rate_hz
    assert abs(ratio - round(ratio)) < 1e-9
    p.reset()
    assert p.time_s == 0.0 and not p.safe
    out = p.get()
    assert set(out) == {s.name for s in p.outputs()}
    assert all(math.isfinite(v) for v in out.values())
    p.step(10 / p.model_rate_hz)
    assert p.time_s == pytest.approx(10 / p.model_rate_hz)
    p.step_to(0.05)
    assert p.time_s == pytest.approx(0.05)
    with pytest.raises(ConfigError, match="multiple of the base step"):
        p.step(0.37 / p.model_rate_hz)
    with pytest.raises(SignalError, match="no signal"):
        p.get(["no_such_signal"])
    inp = p.inputs()[0]
    with pytest.raises(SignalError, match="not finite"):
        p.set({inp.name: float("nan")})
    with pytest.raises(SignalError, match="not an input"):
        p.set({p.outputs()[0].name: 1.0})
    report = p.set({inp.name: inp.max + 1e6 if not inp.values else inp.max})
    assert report.clamped == ([] if inp.values else [inp.name])
    p.safe_state()
    assert p.safe
    p.clear_safe_state()
    assert not p.safe
    p.reset()
    assert p.time_s == 0.0
    d = p.describe()
    assert d["name"] == p.name and len(d["signals"]) == len(sigs)


# --------------------------------------------------------------------------- the car diesel
@pytest.fixture(scope="module")
def diesel() -> PlantModel:
    return get_plant("pc-2.0", noise=False)


def test_diesel_follows_a_torque_demand_on_the_dyno(diesel):
    diesel.reset()
    assert diesel.set({"dyno_speed_rpm": 2000.0, "torque_demand_nm": 150.0}).clamped == []
    diesel.step(3.0)
    out = diesel.get(["speed_rpm", "torque_nm", "dyno_mode"])
    assert out["speed_rpm"] == pytest.approx(2000.0, abs=5.0)
    assert out["torque_nm"] == pytest.approx(150.0, abs=5.0)
    assert out["dyno_mode"] == 1.0  # "speed"
    # same as the executive's own steady state at that point
    ss = diesel.steady_state({"speed_rpm": 2000.0, "torque_nm": 150.0})
    assert diesel.get(["fuel_mg"])["fuel_mg"] == pytest.approx(ss["fuel_mg"], rel=0.03)


def test_diesel_safe_state_ignores_demands_and_clamps(diesel):
    diesel.reset()
    r = diesel.set({"pedal_demand_pct": 150.0, "dyno_mode": "off"})
    assert r.clamped == ["pedal_demand_pct"]
    assert diesel.get(["pedal_demand_pct"])["pedal_demand_pct"] == 100.0
    diesel.safe_state()
    r = diesel.set({"torque_demand_nm": 50.0, "override_soi_deg": 2.0})
    assert set(r.ignored) == {"torque_demand_nm", "override_soi_deg"}
    diesel.clear_safe_state()
    with pytest.raises(UnknownNameError, match="dyno_mode"):
        diesel.set({"dyno_mode": "warp"})
    with pytest.raises(SignalError, match="different dyno modes"):
        diesel.set({"dyno_speed_rpm": 1000.0, "dyno_torque_nm": 10.0})


def test_diesel_reset_parameters(diesel):
    diesel.reset(engine_running=0)
    assert diesel.get(["speed_rpm"])["speed_rpm"] == pytest.approx(0.0, abs=1.0)
    assert diesel.get(["engine_running"])["engine_running"] == 0.0
    diesel.reset(seed=7, noise=1)
    assert diesel.plant.seed == 7 and diesel.plant.noise
    assert diesel.get(["speed_rpm"])["speed_rpm"] > 500.0
    with pytest.raises(SignalError, match="not a parameter"):
        diesel.reset(torque_demand_nm=3.0)
    diesel.reset(noise=0)


def test_diesel_override_reaches_the_ecu(diesel):
    diesel.reset()
    diesel.set({"dyno_speed_rpm": 1800.0, "torque_demand_nm": 100.0, "override_soi_deg": 1.5})
    diesel.step(0.5)
    assert diesel.get(["soi_deg"])["soi_deg"] == pytest.approx(1.5)
    diesel.set({"overrides_enabled": 0})
    diesel.step(0.5)
    assert diesel.get(["soi_deg"])["soi_deg"] != pytest.approx(1.5)
