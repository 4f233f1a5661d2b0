"""The seed speed loop: the reference's experiments E1-E6 (fmi_cosim_002.md, section 4)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant.fmu import speedloop
from plant.fmu.catalog import make_block


def _hold(n_rpm: float, faithful: bool, duration_s: float = 0.2) -> list[tuple[int, float]]:
    """Readings (ticks, n_meas) of the sensor chain at a constant speed."""
    s = make_block("speed-sensor", "s", faithful=1.0 if faithful else 0.0)
    s.start(0.0, 1e-3, {"n1_actual_rpm": n_rpm})
    out = []
    last = 0.0
    for _ in range(round(duration_s / 1e-3)):
        s.do_step()
        if s.y["edge_count"] != last and s.y["edge_count"] >= 3:  # after the first two edges
            out.append((int(s.y["edge_period_ticks"]), s.y["n1_meas_rpm"]))
        last = s.y["edge_count"]
    return out


@pytest.mark.parametrize("n", [1000.0, 2000.0, 3000.0, 3600.0, 4000.0])
def test_e1_count_error_on_the_1us_chain(n):
    m0 = 60.0 * 1e6 / (60 * n)
    readings = _hold(n, faithful=True)
    assert len(readings) > 0.15 * n / 60 * 60 / 60  # about one edge per tooth
    for m, n_meas in readings:
        assert m in (math.floor(m0), math.ceil(m0))
        assert abs(n_meas - n) / n <= 1.0 / (m0 - 1) + 1e-12
    if n == 1000.0:  # 1000 ticks per tooth exactly: no count error at all
        assert {m for m, _ in readings} == {1000}


@pytest.mark.parametrize("n", [1000.0, 3600.0])
def test_fast_timer_matches_the_1us_chain_to_one_count(n):
    fast = sorted({m for m, _ in _hold(n, faithful=False)})
    slow = sorted({m for m, _ in _hold(n, faithful=True)})
    assert abs(min(fast) - min(slow)) <= 1 and abs(max(fast) - max(slow)) <= 1


def test_the_chain_detects_edges_through_the_analogue_stages():
    s = make_block("speed-sensor", "s", faithful=1.0)
    s.start(0.0, 1e-3, {"n1_actual_rpm": 2000.0})
    volts = set()
    for _ in range(5):
        s.do_step()
        volts.add(s.y["cond_square_v"])
        assert abs(s.y["phonic_wheel_v"]) <= 2.0
    assert s.y["edge_count"] == pytest.approx(2000 / 60 * 60 * 0.005, abs=1)
    # the comparator output is a 0/5 V square wave; a speed below the floor reads 0
    s = make_block("speed-sensor", "s")
    s.start(0.0, 1e-3, {"n1_actual_rpm": 5.0})
    for _ in range(300):
        s.do_step()
    assert s.y["n1_meas_rpm"] == 0.0


@pytest.fixture(scope="module")
def runs():
    digital = speedloop.simulate(fmus=False)
    hil = speedloop.simulate(fmus=False, hil=True)
    return digital, hil


@pytest.mark.slow
def test_e2_e3_e4_all_digital_figures(runs):
    f = speedloop.figures(runs[0])
    assert all(f["pass"].values()), f
    assert 0.2 < f["e2_max_err_pct"] <= 0.4  # the +/-1 count at high speed, not zero
    assert len(f["stages"]) == 5
    t = runs[0]["time_s"]
    n = runs[0]["engine.n1_rpm"]
    assert n[np.searchsorted(t, 45.0)] == pytest.approx(3600.0, rel=0.01)
    assert n[-1] < 300.0  # open loop, fuel ramped off at the end


@pytest.mark.slow
def test_e5_hil_against_all_digital(runs):
    f = speedloop.figures(runs[1], runs[0])
    assert all(f["pass"].values()), f
    assert 0.0 < f["e5_max_diff_pct"] <= 1.0  # the DAQ delay and 12-bit LVDT change something
    # the HIL LVDT reading is quantised to 20 mm / 4095
    assert speedloop.build(hil=True, fmus=False).components["actuator"].block.p["lvdt_bits"] == 12


@pytest.mark.slow
def test_e5_hil_over_the_plant_link_on_the_whole_profile(runs):
    """The reference profile with the EEC in its own process over UDP: the in-process HIL
    trace exactly, so the same E2-E5 figures (HIL vs all-digital <= 1 %)."""
    from plant.fmu.hil import simulate_link

    trace, link = simulate_link(fmus=False)
    for k in ("engine.n1_rpm", "sensor.n1_meas_rpm", "actuator.lvdt_pos_mm", "lvdt.x_dmd_mm"):
        np.testing.assert_array_equal(trace[k], runs[1][k])
    f = speedloop.figures(trace, runs[0])
    assert all(f["pass"].values()), f
    assert f["e2_max_err_pct"] <= 0.4 and 0.0 < f["e5_max_diff_pct"] <= 1.0
    assert link["frames"] == 14000 and link["watchdog_trips"] == 0


def test_hil_over_the_plant_link_gives_the_in_process_result():
    """The EEC in its own process, a PlantClient of the served plant side over UDP."""
    from plant.fmu.hil import simulate_link

    prof = {"t_closed_s": 0.5, "t_45_s": 1.0}
    a = speedloop.simulate(2.0, fmus=False, hil=True, profile=prof)
    b, link = simulate_link(2.0, fmus=False, profile=prof)
    for k in ("engine.n1_rpm", "controller.lvdt_dmd_mm", "controller.n1_ref_rpm", "lvdt.x_dmd_mm"):
        np.testing.assert_array_equal(a[k], b[k])
    assert b["controller.n1_ref_rpm"][-1] > a["controller.n1_ref_rpm"][600]  # closed loop ran
    assert link["frames"] == 400 and link["server_steps"] == 2000
    assert link["watchdog_trips"] == 0 and link["address"].startswith("udp://127.0.0.1:")
    assert 0 < link["round_trip"]["p50_us"] < 50_000


def test_served_loop_safe_state_and_a_failing_controller():
    from plant.errors import ConfigError, PlantError, SignalError
    from plant.fmu.hil import SAFE_DEMAND_MM, ServedLoop, simulate_link
    from plant.link.client import PlantClient

    served = ServedLoop(fmus=False)
    client = PlantClient.connect("inproc://lockstep", plant=served, auto_heartbeat=False)
    try:
        assert client.info["setpoints"] == list(ServedLoop.SETPOINTS)
        client.arm()
        client.step(10, values={"controller.lvdt_dmd_mm": 2.0})  # one DAQ frame late
        assert served.master.get("daq_x.y") == 2.0
        with pytest.raises(ConfigError, match="values or set-point keywords, not both"):
            client.step(5, values={"controller.lvdt_dmd_mm": 2.0}, pedal_pct=1.0)
        with pytest.raises(SignalError, match="unknown signal 'lvdt'"):
            client.step(5, values={"lvdt": 2.0})
        client.disarm()  # the safe state: minimum fuel, set-points held off
        assert served.safe
        client.step(15)
        assert served.master.get("daq_x.y") == SAFE_DEMAND_MM
    finally:
        client.close()
        served.close()
    with pytest.raises(PlantError, match=r"controller process failed \(exit 2\).*5 ms frames"):
        simulate_link(0.0123, fmus=False)


def test_e6_fmus_under_the_master_follow_the_call_sequence_and_the_blocks():
    calls: dict[str, list[str]] = {}
    with speedloop.build(
        fmus=True, call_logger=lambda c, m: calls.setdefault(c, []).append(m)
    ) as m:
        rf = m.run(3.0, record=["engine.n1_rpm", "sensor.n1_meas_rpm", "actuator.wf_kg_s"])
    rb = speedloop.simulate(
        3.0, fmus=False, record=["engine.n1_rpm", "sensor.n1_meas_rpm", "actuator.wf_kg_s"]
    )
    for k in ("engine.n1_rpm", "sensor.n1_meas_rpm", "actuator.wf_kg_s"):
        np.testing.assert_allclose(rf[k], rb[k], rtol=1e-12, atol=1e-12)
    assert set(calls) == {"engine", "actuator", "sensor"}
    order = [
        "fmi2Instantiate",
        "fmi2SetupExperiment",
        "fmi2EnterInitializationMode",
        "fmi2ExitInitializationMode",
        "fmi2DoStep",
        "fmi2Terminate",
        "fmi2FreeInstance",
    ]
    for c, log in calls.items():
        names = [x.split("(")[0] for x in log]
        firsts = [names.index(n) for n in order]
        assert firsts == sorted(firsts), c
        assert names.count("fmi2DoStep") == 3000
        assert names[-2:] == ["fmi2Terminate", "fmi2FreeInstance"]
        # every step: set inputs -> doStep -> get outputs
        i = names.index("fmi2DoStep")
        assert names[i - 1] == "fmi2SetReal" and names[i + 1] == "fmi2GetReal"
