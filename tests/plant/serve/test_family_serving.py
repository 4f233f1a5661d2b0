"""A plant of the family other than the car diesel, served over UDP: its own stream layout,
set-points by input name, the watchdog's safe state, and the CLI entry points."""

from __future__ import annotations

import json
import math

import pytest

from calibrate.cli import main as calibrate_main
from plant import family
from plant.errors import RemoteError, SignalError
from plant.link import protocol as P
from plant.link.client import PlantClient
from plant.link.served import ServedPlant
from tests.plant.flywheel import Flywheel
from tests.plant.serve.conftest import served

pytestmark = [pytest.mark.network, pytest.mark.timeout(60)]


@pytest.fixture
def flywheel_registered(monkeypatch):
    monkeypatch.setattr(family, "_REGISTRY", dict(family._REGISTRY))
    family.list_plants()  # builtins first
    family.register_plant(
        "flywheel", "tests.plant.flywheel:make", family="test", description="test plant"
    )


def test_served_flywheel_streams_its_own_signals_and_takes_inputs_by_name(no_thread_leak):
    plant = ServedPlant(Flywheel())
    with (
        served("fast", plant=plant, max_speedup=20.0) as (_srv, _p, addr),
        PlantClient.connect(addr) as c,
    ):
        assert c.info["signals"] == ["speed_rpm", "current_a", "voltage_v"]
        assert c.info["layout"] != P.LAYOUT_ID
        assert "speed_demand_rpm" in c.info["setpoints"]
        with pytest.raises(SignalError):
            c.set_values({"no_such_input": 1.0})  # refused before sending
        with pytest.raises(RemoteError, match=r"armed"):
            c.set_values({"speed_demand_rpm": 1000.0})
        c.arm()
        r = c.set_values({"speed_demand_rpm": 2000.0, "load_torque_nm": 9.0})
        assert r["clamped"] == ["load_torque_nm"]
        m = c.wait_for(lambda m: abs(m.values["speed_rpm"] - 2000.0) < 20.0, 20.0)
        assert set(m.values) == {"speed_rpm", "current_a", "voltage_v"}
        assert 0.0 < m.values["voltage_v"] <= 24.0
        c.disarm()  # the plant's safe state: voltage off, the flywheel coasts down
        m = c.wait_for(lambda m: m.safe and m.values["voltage_v"] == 0.0, 10.0)
        assert math.isfinite(m.values["speed_rpm"])
        assert plant.model.safe


def test_layout_registry_round_trip():
    lay = P.register_layout(("a_rpm", "b_nm"))
    assert P.register_layout(["a_rpm", "b_nm"]) is lay
    m = P.Measurement(1.5, 3, 1, P.State.ARMED, False, {"a_rpm": 2.0}, layout=lay.layout_id)
    back = P.decode_measurement_payload(P.encode_measurement_payload(m))
    assert back.values["a_rpm"] == 2.0 and math.isnan(back.values["b_nm"])
    assert back.layout == lay.layout_id
    # an unknown layout id is refused, not mislabelled
    raw = bytearray(P.encode_measurement_payload(m))
    raw[22:26] = (0xDEADBEEF).to_bytes(4, "big")
    with pytest.raises(Exception, match="layout"):
        P.decode_measurement_payload(bytes(raw))


def test_plant_list_shows_every_plant_with_signals(flywheel_registered, capsys):
    assert calibrate_main(["plant", "list", "flywheel", "pc-2.0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    names = [p["name"] for p in out["plants"]]
    assert names == ["flywheel", "pc-2.0"]
    fly = out["plants"][0]
    assert fly["model_rate_hz"] == 1000.0 and fly["control_rate_hz"] == 100.0
    causal = {s["name"]: s["causality"] for s in fly["signals"]}
    assert causal["speed_demand_rpm"] == "input" and causal["speed_rpm"] == "output"
    assert calibrate_main(["plant", "list", "nope"]) == 2
    assert "flywheel" in capsys.readouterr().err  # the message names the family


def test_python_m_plant_serve_a_family_plant(flywheel_registered, capsys):
    from plant.__main__ import main

    args = ["--udp", "127.0.0.1:0", "--clock", "fast", "--duration-s", "0.3", "--json"]
    rc = main(["serve", "--model", "flywheel", *args])
    assert rc == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("listening udp://")
    assert json.loads(lines[-1])["statistics"]["steps"] > 0
    assert main(["serve", "--model", "flywheel", "--udp", "127.0.0.1:0", "--part", "engine"]) == 2


def test_steady_of_a_family_plant(flywheel_registered, capsys):
    rc = calibrate_main(
        ["plant", "steady", "--model", "flywheel", "--input", "voltage_demand_v=12", "--json"]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["speed_rpm"] == pytest.approx(2203.68, rel=1e-3)
    assert calibrate_main(["plant", "steady", "--model", "flywheel", "--input", "x"]) == 2


def test_flywheel_served_over_can_with_its_own_database(no_thread_leak):
    import itertools

    from plant.link.can.family import FamilyCodec
    from plant.link.server import PlantServer, ServerConfig
    from plant.link.transport_can import CanServerTransport

    plant = ServedPlant(Flywheel())
    cc = FamilyCodec(plant.model)
    channel = f"family-{next(itertools.count())}-{id(plant)}"
    srv = PlantServer(
        plant,
        [CanServerTransport("virtual", channel, can_codec=cc)],
        ServerConfig(clock="fast", max_speedup=4.0, watchdog_s=2.0),
    )
    srv.start()
    try:
        with PlantClient.connect(f"can://virtual/{channel}", can_codec=cc) as c:
            assert c.info["setpoints"] == ["speed_demand_rpm", "voltage_demand_v", "load_torque_nm"]
            c.arm()
            r = c.set_values({"speed_demand_rpm": 1500.0})
            assert r["clamped"] == []
            m = c.wait_for(lambda m: abs(m.values["speed_rpm"] - 1500.0) < 20.0, 20.0)
            assert set(m.values) == {"speed_rpm", "current_a", "voltage_v"}
            with pytest.raises(SignalError):
                c.set_values({"torque_demand_nm": 1.0})  # not an input of this plant
            c.disarm()
            c.wait_for(lambda m: m.safe and m.values["voltage_v"] == 0.0, 10.0)
    finally:
        srv.stop()


def test_drive_cycle_of_a_family_plant_is_refused(flywheel_registered, capsys):
    assert calibrate_main(["plant", "simulate", "--model", "flywheel"]) == 2
    assert "car diesel" in capsys.readouterr().err
    assert calibrate_main(["plant", "simulate", "--model", "nope"]) == 2
    assert "pc-2.0" in capsys.readouterr().err
    assert calibrate_main(["plant", "steady", "--model", "pc-2.0", "--speed-rpm", "2000"]) == 2
    assert "--torque-nm" in capsys.readouterr().err
