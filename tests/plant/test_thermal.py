"""Engine warm-up: coolant / oil temperature with thermostat, cold friction in the fuel."""

from __future__ import annotations

import numpy as np
import pytest

from plant.errors import ConfigError
from plant.executive import Plant
from plant.models import engine as eng
from plant.models import thermal as th


def test_thermostat_and_friction_factor() -> None:
    assert th.thermostat(20.0) == 0.0 and th.thermostat(th.T_FULL + 1) == 1.0
    assert 0.0 < th.thermostat(88.0) < 1.0
    assert th.friction_factor(85.0) == 1.0  # warm: the warm-engine fit holds
    assert th.friction_factor(20.0) == pytest.approx(1.0 + th.K_FRIC)
    assert th.friction_factor(-20.0) > th.friction_factor(0.0) > th.friction_factor(40.0)


def test_warm_up_time_and_thermostat_equilibrium() -> None:
    # pc-2.0 (2 L), 15 kW rejected: about 1.9 kg/h of fuel; 20 -> 82 degC in minutes
    fuel = 15_000.0 / th.K_Q / 42.5e6 * 3600.0
    t_c = t_o = 20.0
    t = 0.0
    while t_c < th.T_OPEN and t < 3600.0:
        t_c, t_o = th.thermal_step(t_c, t_o, fuel, 42.5e6, 20.0, 2.0, 1.0)
        t += 1.0
    assert 180.0 < t < 420.0
    for _ in range(3600):  # then held by the thermostat, not boiling
        t_c, t_o = th.thermal_step(t_c, t_o, fuel, 42.5e6, 20.0, 2.0, 1.0)
    assert th.T_OPEN < t_c < th.T_FULL and t_c < t_o < t_c + 15.0  # oil runs hotter


@pytest.fixture(scope="module")
def plant() -> Plant:
    p = Plant("pc-2.0", noise=False)
    p.reset()
    return p


def test_plant_reports_coolant_temperature_never_nan(plant: Plant) -> None:
    plant.reset()
    m = plant.measured()
    assert "t_coolant_c" in plant.channels
    assert th.T_OPEN - 1.0 < m["t_coolant_c"] < th.T_FULL  # conditioned (warm) engine
    assert all(np.isfinite(v) for v in m.values())


def test_cold_start_costs_fuel_and_the_engine_warms(plant: Plant) -> None:
    plant.reset()
    warm = [plant.step(1000)["fuel_kg_h"] for _ in range(20)]
    st = plant.snapshot()
    eng.set_temperatures(st.arrays["x"], 20.0)
    plant.reset(st)
    rows = [plant.step(1000) for _ in range(20)]
    cold = [r["fuel_kg_h"] for r in rows]
    temps = [r["t_coolant_c"] for r in rows]
    assert abs(rows[-1]["speed_rpm"] - 800.0) < 20.0  # the idle governor holds speed ...
    assert np.mean(cold) > 1.3 * np.mean(warm)  # ... with more fuel against cold friction
    assert 20.0 < temps[0] < temps[-1] < 30.0  # warming, slowly at idle
    with pytest.raises(ConfigError, match=r"outside -50\.\.150"):
        eng.set_temperatures(st.arrays["x"], float("nan"))


def test_cold_start_share_shows_on_a_cycle(tmp_path) -> None:
    """A cycle started cold costs fuel (cold friction until warm); the warm start is the
    default and is what the engine's own start temperature gives."""
    from plant.simulation import simulate_cycle

    # an urban stretch: idle, pull away to 35 km/h, cruise, stop, twice (120 s)
    t = [0, 10, 20, 40, 50, 60, 70, 80, 100, 110, 120]
    v = [0, 0, 35, 35, 0, 0, 0, 35, 35, 0, 0]
    csv = tmp_path / "urban.csv"
    csv.write_text("time_s,speed_kmh\n" + "".join(f"{a},{b}\n" for a, b in zip(t, v, strict=True)))
    warm = simulate_cycle(str(csv), record_hz=5.0)
    cold = simulate_cycle(str(csv), record_hz=5.0, start_temp_c=23.0)
    assert warm.info["start_temp_c"] is None and cold.info["start_temp_c"] == 23.0
    ratio = cold.summary["fuel_kg"] / warm.summary["fuel_kg"]
    assert 1.08 < ratio < 1.6, ratio  # cold friction, +60 % fmep at 20 degC oil
    assert 23.0 < cold.summary["t_coolant_end_c"] < 60.0  # warming, far from warm
    assert warm.summary["t_coolant_end_c"] > th.T_OPEN - 1.0
    with pytest.raises(ConfigError, match=r"outside -50\.\.150"):
        simulate_cycle(str(csv), start_temp_c=400.0)
