"""EngineCoupling configuration and exchange against an in-process (test-double) engine."""

from __future__ import annotations

import math

import pytest

from plant.errors import ConfigError
from plant.link.client import PlantClient
from plant.link.coupling import EngineCoupling
from tests.plant.serve.fakeplant import FakePlant

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def engine(no_thread_leak):
    plant = FakePlant(noise=False)
    with PlantClient.connect("inproc", plant=plant, clock="lockstep") as c:
        yield c, plant


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"mode": "x-alpha"}, "coupling mode"),
        ({"link_hz": 300.0}, "whole number"),
        ({"link_hz": -1.0}, "positive"),
    ],
)
def test_bad_configuration(engine, kw, match):
    with pytest.raises(ConfigError, match=match):
        EngineCoupling(engine[0], engine_inertia_kgm2=0.2, **kw)


def test_m_alpha_exchange_sends_load_with_sync_term(engine):
    client, plant = engine
    cpl = EngineCoupling(client, mode="m-alpha", link_hz=10.0, engine_inertia_kgm2=0.2)
    assert cpl.period_steps == 100 and cpl.lockstep
    assert cpl.k_sync == pytest.approx(0.2 / 0.2 * 2 * math.pi / 60)
    cpl.arm()

    class Vehicle:
        def __init__(self):
            self.inputs = []

        def set_inputs(self, **kw):
            self.inputs.append(kw)
            return {"clamped": []}

    veh = Vehicle()
    cpl.exchange(veh, {"speed_rpm": 900.0, "torque_nm": 30.0, "pedal_pct": 12.0})
    assert veh.inputs[0] == {"dyno_mode": "speed"}  # the vehicle keeps the crankshaft
    sent = [kw for name, kw in plant.calls if name == "set_inputs"][-1]
    assert sent["dyno_mode"] == "torque" and sent["dyno_value"] == 30.0  # no engine speed yet
    assert sent["pedal_pct"] == 12.0
    assert plant.time_s == pytest.approx(0.1)  # the engine advanced one link period
    n_e = cpl.engine_speed_rpm
    assert veh.inputs[-1] == {"engine_speed_rpm": n_e, "engine_torque_nm": cpl.engine_torque_nm}
    cpl.exchange(veh, {"speed_rpm": 900.0, "torque_nm": 30.0, "pedal_pct": 12.0})
    sent = [kw for name, kw in plant.calls if name == "set_inputs"][-1]
    assert sent["dyno_value"] == pytest.approx(30.0 + cpl.k_sync * (n_e - 900.0))
    cpl.safe()
    assert client.status()["state"] == "disarmed"
    st = cpl.stats()
    assert st["exchanges"] == 2 and st["mode"] == "m-alpha"
