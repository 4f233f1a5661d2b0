"""The HIL rig: the engine served by ``python -m plant serve`` in another process, the
controller here; watchdog, bad parameters, MIL vs HIL over loopback UDP.

Every run is bounded (a real-time slice of the scenario, the link's own timeouts) and stops by
itself.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from plant import rig
from plant.errors import PlantError
from plant.link.client import PlantClient


@pytest.mark.timeout(120)
def test_bad_parameter_is_reported():
    with pytest.raises(PlantError, match="no_such_param"):
        rig.start_engine("turbojet", params={"no_such_param": 1.0})


@pytest.mark.timeout(120)
def test_watchdog_trips_the_served_engine_to_its_safe_state():
    proc, address = rig.start_engine("turbojet", params={"ecu_internal": 0}, watchdog_ms=300)
    try:
        with PlantClient.connect(address, timeout_s=2.0, auto_heartbeat=False) as c:
            assert "ext_fuel_cmd_kg_s" in c.info["setpoints"]
            c.arm()
            c.set_values({"ext_fuel_cmd_kg_s": 0.05})
            assert not c.latest().safe
            time.sleep(0.8)  # no heartbeat, no set-point: the watchdog trips
            m = c.wait_for(lambda m: m.safe, 3.0)
            assert m.safe
        stats = rig.stop_engine(proc)
        assert stats["statistics"]["watchdog_trips"] == 1
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


@pytest.mark.timeout(180)
def test_turbojet_hil_agrees_with_mil():
    from plant.turbojet.experiments import FLIGHT_MANOEUVRE, compare, run_loop
    from plant.turbojet.hil import run_hil_loop

    prof = dataclasses.replace(FLIGHT_MANOEUVRE, t_end_s=14.0)  # trim, PLA step, N_max
    hil, stats = run_hil_loop(prof)
    mil = run_loop(prof)
    d = compare(mil, hil)
    assert d["n_pct_rms"] <= 0.5 and d["n_pct_max"] <= 2.0
    assert 100 * d["cpr_rms"] / 4.0 <= 1.0
    assert d["fuel_pct_rms"] <= 2.0 and d["thrust_pct_rms"] <= 2.0
    assert d["n_lag_s"] <= 0.3
    assert stats["engine"]["commands"]["cmd.SetPoint"] >= len(hil["time_s"])
    assert np.max(hil["n_pct"]) > 99.0  # the step really happened over the link


@pytest.mark.timeout(180)
def test_gas_turbine_hil_agrees_with_sil():
    from plant.gasturbine.experiments import LoadProfile, compare, run_loop
    from plant.gasturbine.hil import run_hil_loop

    prof = LoadProfile(((0.0, 0.5), (2.0, 0.5), (3.0, 0.75), (10.0, 0.75)), 10.0, (2.0,))
    hil, stats = run_hil_loop(prof)
    sil = run_loop(prof, delay_ticks=0)
    d = compare(sil, hil)
    assert d["ngg_pct_rms"] <= 0.3 and d["npt_pct_rms"] <= 0.3
    assert d["ngg_pct_max"] <= 1.0 and d["npt_pct_max"] <= 1.0
    assert d["fuel_pct_rms"] <= 1.0 and d["fuel_pct_max"] <= 5.0
    assert hil["n_pt_pct"].min() < 99.0  # the load step really happened over the link
    assert stats["engine"]["watchdog_trips"] == 0


def test_serve_param_parsing():
    from plant.errors import ConfigError
    from plant.serve import _params

    assert _params(["ecu_internal=0", " load0_mw = 18.5"]) == {
        "ecu_internal": 0.0,
        "load0_mw": 18.5,
    }
    for bad in ("ecu_internal", "=1", "x=abc"):
        with pytest.raises(ConfigError, match="NAME=NUMBER"):
            _params([bad])
