"""CAN database generated per plant of the family from its signals."""

from __future__ import annotations

import cantools
import pytest

from plant.errors import ConfigError
from plant.family import PlantSignal
from plant.link.can import family as canfam
from plant.link.can.cli import main
from tests.plant.flywheel import Flywheel


def test_flywheel_database_carries_its_outputs_and_inputs(tmp_path):
    plant = Flywheel()
    db = cantools.database.load_string(canfam.plant_dbc(plant), database_format="dbc")
    meas = db.get_message_by_name("FLYWHEEL_MEAS_1")
    assert [s.name for s in meas.signals][2:] == ["speed_rpm", "current_a", "voltage_v"]
    speed = meas.get_signal_by_name("speed_rpm")
    assert (speed.minimum, speed.maximum, speed.scale, speed.offset) == (-100, 6000, 0.01, -100)
    assert speed.unit == "rpm"
    sp = db.get_message_by_name("FLYWHEEL_SET_1")
    assert "speed_demand_rpm_valid" in [s.name for s in sp.signals]
    assert sp.senders == ["BENCH"] and meas.senders == ["PLANT"]
    # the link messages are the shared ones
    assert {"BENCH_HEARTBEAT", "BENCH_COMMAND", "PLANT_REPLY", "PLANT_TIME"} <= {
        m.name for m in db.messages
    }
    # round trip of a measurement with cantools (physical values within a resolution step)
    data = meas.encode(
        {"e2e_crc": 0, "e2e_counter": 1, "speed_rpm": 1234.56, "current_a": 1.5, "voltage_v": 12}
    )
    back = meas.decode(data)
    assert back["speed_rpm"] == pytest.approx(1234.56, abs=0.01)
    # the hash follows the layout: a different range gives another hash
    h = canfam.layout_hash(plant)
    assert h == canfam.layout_hash(Flywheel())
    other = Flywheel()
    other._signals = (*other._signals[:3], PlantSignal("speed_rpm", "rpm", 0, 9000, "output"))
    other._family_signal_table = None
    assert canfam.layout_hash(other) != h


def test_oversized_signal_is_refused():
    plant = Flywheel()
    plant._signals = (
        *plant._signals,
        PlantSignal("huge_pa", "Pa", 0.0, 1e12, "output", resolution=1e-6),
    )
    with pytest.raises(ConfigError, match="huge_pa"):
        canfam.plant_layout(plant)


def test_write_and_check_a_family_dbc(tmp_path, monkeypatch, capsys):
    from plant import family

    monkeypatch.setattr(family, "_REGISTRY", dict(family._REGISTRY))
    family.list_plants()
    family.register_plant("flywheel", "tests.plant.flywheel:make", family="test")
    path = tmp_path / "flywheel.dbc"
    assert main(["--model", "flywheel", "--write-dbc", str(path)]) == 0
    assert path.read_text() == canfam.plant_dbc(Flywheel())
    assert main(["--model", "flywheel", "--check-dbc", str(path)]) == 0
    assert main(["--check-dbc", str(path)]) == 1  # not the car diesel's database
    assert main(["--model", "nope", "--check-dbc", str(path)]) == 2
    assert "flywheel" in capsys.readouterr().err
