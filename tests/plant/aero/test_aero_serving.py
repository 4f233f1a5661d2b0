"""The aviation diesel served over UDP like the car diesel: its own stream, set-points by input
name, the watchdog's safe state (fuel off, fine pitch), and the CLI entry points."""

from __future__ import annotations

import json

import pytest

from calibrate.cli import main as calibrate_main
from plant.family import get_plant
from plant.link.client import PlantClient
from plant.link.served import ServedPlant
from tests.plant.serve.conftest import served

pytestmark = [pytest.mark.network, pytest.mark.timeout(120)]


def test_served_aero_diesel_starts_governs_and_goes_safe(no_thread_leak):
    plant = ServedPlant(get_plant("aero-diesel"))
    # the fast clock's watchdog counts simulated time: 1 s at 5x real time leaves the client's
    # heartbeats 200 ms of wall time on a loaded machine
    with (
        served("fast", plant=plant, max_speedup=5.0, watchdog_s=1.0) as (_srv, _p, addr),
        PlantClient.connect(addr) as c,
    ):
        assert {"speed_rpm", "prop_pitch_deg", "oil_p_bar", "ecu_mode"} <= set(c.info["signals"])
        assert {"engine_on", "fuel_cmd_pct", "altitude_m"} <= set(c.info["setpoints"])
        c.arm()
        assert c.set_values({"engine_on": 1.0, "fuel_cmd_pct": 0.0})["clamped"] == []
        c.wait_for(lambda m: abs(m.values["speed_rpm"] - 800.0) < 10.0, 30.0)
        r = c.set_values({"prop_speed_set_rpm": 2500.0})
        assert r["clamped"] == ["prop_speed_set_rpm"]  # 1800..2400 rpm: clamped and reported
        c.set_values({"fuel_cmd_pct": 100.0, "prop_speed_set_rpm": 2200.0})
        m = c.wait_for(
            lambda m: (
                abs(m.values["speed_rpm"] - 2200.0) < 10.0 and m.values["prop_pitch_deg"] > 15.0
            ),
            30.0,
        )
        assert m.values["power_kw"] > 150.0
        c.disarm()  # safe state: fuel off, starter off, pitch to the fine stop
        m = c.wait_for(
            lambda m: m.safe and m.values["rack_pct"] == 0.0 and m.values["prop_pitch_deg"] == 12.0,
            10.0,
        )
        c.wait_for(lambda m: m.values["speed_rpm"] == 0.0, 30.0)
        assert plant.model.safe


def test_python_m_plant_serve_aero_diesel(capsys):
    from plant.__main__ import main

    args = ["--udp", "127.0.0.1:0", "--clock", "fast", "--duration-s", "0.3", "--json"]
    assert main(["serve", "--model", "aero-diesel", *args]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("listening udp://")
    assert json.loads(lines[-1])["statistics"]["steps"] > 0


def test_steady_of_the_aero_diesel_over_altitude(capsys):
    args = ["plant", "steady", "--model", "aero-diesel", "--json", "--input", "fuel_cmd_pct=100"]
    assert calibrate_main([*args, "--input", "altitude_m=5000"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["speed_rpm"] == 2200.0 and out["power_kw"] == pytest.approx(145.3, abs=1.0)
    assert calibrate_main([*args, "--input", "warp_pct=1"]) == 2
    assert "no signal 'warp_pct'" in capsys.readouterr().err
