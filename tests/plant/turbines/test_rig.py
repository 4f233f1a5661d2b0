"""The HIL rig: per-plant payload codec, engine served in another process, watchdog, MIL vs HIL.

Loopback only; every run is bounded (a speed-up of 2 over a slice of the scenario, and the
rig's own timeouts) and stops by itself.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from plant import rig
from plant.errors import FrameError, TransportError
from plant.link import protocol as P


def test_payload_codec_round_trip_and_layout_check():
    lid = rig.layout_id(["a_kg_s", "b_deg"])
    assert lid == rig.layout_id(["a_kg_s", "b_deg"]) != rig.layout_id(["b_deg", "a_kg_s"])
    sp = rig.encode_setpoint(lid, [1.5, math.nan])
    v = rig.decode_setpoint(sp, lid, 2)
    assert v[0] == 1.5 and math.isnan(v[1])
    with pytest.raises(FrameError) as exc:
        rig.decode_setpoint(sp, lid + 1, 2)
    assert exc.value.reason == "layout"
    with pytest.raises(FrameError) as exc:
        rig.decode_setpoint(sp[:-1], lid, 2)
    assert exc.value.reason == "payload"
    ms = rig.encode_measurement(lid, 1.25, 1250, True, [3.0, 4.0])
    assert rig.decode_measurement(ms, lid, 2) == (1.25, 1250, True, (3.0, 4.0))
    frame = bytearray(P.encode_frame(P.MsgId.SETPOINT, sp, 7))
    assert P.decode_frame(bytes(frame)).payload == sp
    frame[12] ^= 0xFF
    with pytest.raises(FrameError) as exc:
        P.decode_frame(bytes(frame))
    assert exc.value.reason == "crc"


@pytest.mark.timeout(120)
def test_watchdog_and_wrong_plant_are_caught():
    proc, host, port = rig.start_engine("turbojet", params={"ecu_internal": 0})
    try:
        wrong = rig.RigClient(host, port, "gt-2shaft")
        with pytest.raises(TransportError, match="not 'gt-2shaft'"):
            wrong.hello()
        wrong.close()
        c = rig.RigClient(host, port, "turbojet")
        body = c.hello()
        assert "ext_fuel_cmd_kg_s" in body["inputs"] and "n_rpm" in body["outputs"]
        c.send({"ext_fuel_cmd_kg_s": 0.05})
        c.wait_measurement(5.0)
        assert c.latest is not None and not c.latest[2]
        time.sleep(1.2)  # no set-point for longer than the 0.5 s watchdog
        c.poll()  # drain what queued up while we slept (a full buffer drops the newest)
        time.sleep(0.05)
        c.poll()
        assert c.latest[2], "the engine must be in its safe state"
        stats = c.stop()
        assert stats["watchdog_trips"] == 1
        assert stats["sequence"].get("ok", 0) >= 1
        c.close()
        proc.wait(10)
        assert proc.returncode == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


@pytest.mark.timeout(180)
def test_turbojet_hil_agrees_with_mil():
    from plant.turbojet.experiments import FLIGHT_MANOEUVRE, compare, run_loop
    from plant.turbojet.hil import run_hil_loop
    from plant.turbojet.scenarios import _on_grid

    prof = dataclasses.replace(FLIGHT_MANOEUVRE, t_end_s=16.0)  # trim, PLA step, N_max
    hil, stats = run_hil_loop(prof, speedup=2.0)
    mil = run_loop(prof)
    d = compare(mil, _on_grid(hil, mil["time_s"]))
    assert d["n_pct_rms"] <= 0.5 and d["n_pct_max"] <= 2.0
    assert 100 * d["cpr_rms"] / 4.0 <= 1.0
    assert d["fuel_pct_rms"] <= 2.0 and d["thrust_pct_rms"] <= 2.0
    assert d["n_lag_s"] <= 0.3
    assert stats["engine"]["frames_rx"] >= len(hil["time_s"])  # every tick reached the engine
    assert np.max(hil["n_pct"]) > 99.0  # the step really happened over the link


@pytest.mark.timeout(180)
def test_gas_turbine_hil_agrees_with_sil():
    from plant.gasturbine.experiments import LoadProfile, compare, run_loop
    from plant.gasturbine.hil import run_hil_loop
    from plant.turbojet.scenarios import _on_grid

    prof = LoadProfile(((0.0, 0.5), (3.0, 0.5), (4.0, 0.75), (12.0, 0.75)), 12.0, (3.0,))
    hil, stats = run_hil_loop(prof, speedup=2.0)
    sil = run_loop(prof, delay_ticks=0)
    d = compare(sil, _on_grid(hil, sil["time_s"]))
    assert d["ngg_pct_rms"] <= 0.3 and d["npt_pct_rms"] <= 0.3
    assert d["ngg_pct_max"] <= 1.0 and d["npt_pct_max"] <= 1.0
    assert d["fuel_pct_rms"] <= 1.0 and d["fuel_pct_max"] <= 5.0
    assert hil["n_pt_pct"].min() < 99.0  # the load step really happened over the link
    assert stats["engine"]["watchdog_trips"] == 0
