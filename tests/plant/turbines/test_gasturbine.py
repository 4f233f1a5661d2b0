"""Two-shaft gas turbine (reference gas_turbine_003): load line, min-max loops, E2-E4."""

from __future__ import annotations

import numpy as np
import pytest

from plant.errors import ConfigError, OperatingPointError
from plant.gasturbine import model as m
from plant.gasturbine.controller import (
    LOOP_ACC,
    LOOP_DEC,
    LOOP_NGGMAX,
    LOOP_NPTMAX,
    LOOP_TIT,
    GtControllerSettings,
)
from plant.gasturbine.experiments import (
    LOAD_STEPS,
    LoadProfile,
    compare,
    load_step_figures,
    run_loop,
    sustained_oscillation,
)
from plant.gasturbine.scenarios import parse_sampling, run_scenario, sweep_checks
from plant.gasturbine.schedule import vigv_schedule
from plant.gasturbine.steady import trim

P_D = 24.77


@pytest.fixture(scope="module")
def params() -> np.ndarray:
    return m.make_params()


@pytest.fixture(scope="module")
def sweep():
    return {ms: run_scenario("load-steps", sampling_ms=ms) for ms in (53, 75, 102)}


def test_design_point_is_exact(params):
    o = trim(params, P_D).outputs
    assert o["n_gg_rpm"] == pytest.approx(9705.0, rel=1e-3)
    assert o["fuel_kg_s"] == pytest.approx(1.449, rel=5e-3)
    assert o["egt_c"] == pytest.approx(543.0, abs=2.0)
    assert o["exhaust_kg_s"] == pytest.approx(80.4, abs=0.2)
    assert o["power_mw"] == pytest.approx(P_D, rel=1e-4)
    assert o["cpr"] == pytest.approx(14.0, rel=1e-3)
    assert o["eta_th_pct"] == pytest.approx(34.2, abs=0.1)
    assert o["tit_c"] == pytest.approx(1191.0, abs=2.0)


# E1: load line at N_PT = 7700 rpm, +/-0.5 %
@pytest.mark.parametrize(
    ("load", "ngg", "vigv", "fuel", "tit", "egt", "cpr", "air", "eta"),
    [
        (0.90, 9502, 0.0, 1.337, 1151, 531, 13.21, 75.6, 33.3),
        (0.75, 9288, -2.7, 1.170, 1087, 513, 12.00, 70.3, 31.7),
        (0.60, 9094, -6.8, 1.004, 1019, 495, 10.75, 64.5, 29.6),
        (0.50, 8948, -9.9, 0.893, 970, 484, 9.88, 60.5, 27.7),
        (0.40, 8784, -13.4, 0.783, 918, 473, 8.97, 56.0, 25.3),
    ],
)
def test_load_line(params, load, ngg, vigv, fuel, tit, egt, cpr, air, eta):
    o = trim(params, load * P_D).outputs
    rel = 0.005
    assert o["n_gg_rpm"] == pytest.approx(ngg, rel=rel)
    assert o["vigv_deg"] == pytest.approx(vigv, abs=0.15)
    assert o["fuel_kg_s"] == pytest.approx(fuel, rel=rel)
    assert o["tit_c"] + 273.15 == pytest.approx(tit + 273.15, rel=rel)
    assert o["egt_c"] + 273.15 == pytest.approx(egt + 273.15, rel=rel)
    assert o["cpr"] == pytest.approx(cpr, rel=rel)
    assert o["airflow_kg_s"] == pytest.approx(air, rel=rel)
    assert o["eta_th_pct"] == pytest.approx(eta, rel=rel)
    assert o["n_pt_rpm"] == 7700.0


def test_vigv_schedule():
    assert vigv_schedule(0.5) == -35.0
    assert vigv_schedule(0.80) == -35.0
    assert vigv_schedule(0.97) == 0.0 and vigv_schedule(1.05) == 0.0
    assert vigv_schedule(0.885) == pytest.approx(-17.5)


def test_vigv_closing_cuts_airflow(params):
    from plant.gasturbine.steady import make_inputs

    st = trim(params, 0.5 * P_D)
    x = st.x.copy()
    y_open = np.zeros(m.N_Y)
    m.outputs(x, st.u, params, y_open)
    x[7] = -25.0
    y_closed = np.zeros(m.N_Y)
    m.outputs(x, make_inputs(st.u[0], -25.0, st.load_mw), params, y_closed)
    air = m.OUT_INDEX["airflow_kg_s"]
    assert y_closed[air] < 0.9 * y_open[air]


@pytest.mark.parametrize("ms", [53, 75, 102])
def test_load_steps_meet_the_limits(sweep, ms):
    bad = [c.line() for c in sweep[ms].checks if not c.ok]
    assert not bad, bad


def test_reference_figures_at_53_ms(sweep):
    f = sweep[53].figures
    assert f["npt_min_step1"] == pytest.approx(0.966, abs=0.005)
    assert f["npt_min_step2"] == pytest.approx(0.970, abs=0.005)
    assert f["npt_max_drop"] == pytest.approx(1.053, abs=0.005)
    assert f["ngg_max"] <= 1.002
    assert f["tit_peak_c"] == pytest.approx(1215.0, abs=5.0)
    assert f["egt_peak_c"] == pytest.approx(557.0, abs=3.0)
    assert f["fuel_min_kg_s"] >= 0.68
    for i in (1, 2, 3):
        assert 4.5 <= f[f"settling_{i}_s"] <= 6.0


def test_acceleration_and_deceleration_loops_take_over(sweep):
    tr = sweep[53].trace
    t, al = tr["time_s"], tr["active_loop"]
    assert np.mean(al[(t > 20.2) & (t < 22.0)] == LOOP_ACC) > 0.8
    assert np.mean(al[(t > 60.3) & (t < 62.0)] == LOOP_DEC) > 0.8
    assert np.mean(al[t > 70.0] == 0) == 1.0  # the governor in steady state


def test_speed_limiters_take_over():
    tr = run_loop(LOAD_STEPS, settings=GtControllerSettings(n_gg_max=0.97))
    assert tr["n_gg_pct"].max() <= 97.3
    assert np.any(tr["active_loop"] == LOOP_NGGMAX)
    # a speed reference above the PT limit: the limiter, not the governor, sets the speed
    from plant.family import get_plant

    p = get_plant("gt-2shaft", controller={"n_pt_max": 1.02})
    p.set({"n_pt_ref_rpm": 7700.0 * 1.04})
    p.step(30.0)
    out = p.get(["n_pt_rpm", "active_loop"])
    assert out["active_loop"] == LOOP_NPTMAX
    assert out["n_pt_rpm"] / 7700.0 == pytest.approx(1.02, abs=0.002)


def test_optional_tit_limiter():
    tr = run_loop(LOAD_STEPS, settings=GtControllerSettings(tit_max_c=1150.0))
    assert np.any(tr["active_loop"] == LOOP_TIT)
    assert tr["tit_c"].max() < 1190.0


def test_oscillation_grows_with_sampling_time(sweep):
    res = [sweep[ms] for ms in (53, 75, 102)]
    checks = sweep_checks(res, [53, 75, 102])
    bad = [c.line() for c in checks if not c.ok]
    assert not bad, bad
    # the negative test: more governor gain at 102 ms oscillates, the reference gains do not
    hot = run_loop(LOAD_STEPS, settings=GtControllerSettings(period_s=0.102, kp=60, ki=40))
    assert sustained_oscillation(hot, 20.0, 40.0)
    assert not sustained_oscillation(res[2].trace, 20.0, 40.0)


def test_sil_and_emulated_hil_agree():
    cs = GtControllerSettings()
    d = compare(run_loop(LOAD_STEPS, settings=cs, delay_ticks=0), run_loop(LOAD_STEPS))
    assert d["ngg_pct_rms"] <= 0.3 and d["npt_pct_rms"] <= 0.3
    assert d["ngg_pct_max"] <= 1.0 and d["npt_pct_max"] <= 1.0
    assert d["fuel_pct_rms"] <= 1.0 and d["fuel_pct_max"] <= 5.0
    assert d["npt_pct_max"] > 0.01  # the delay is there


def test_grid_mode_holds_speed_and_takes_the_power():
    from plant.family import get_plant

    p = get_plant("gt-2shaft", controller={"droop": 0.04})
    p.set({"grid": "grid"})
    p.step(1.0)
    p0 = p.get(["power_mw"])["power_mw"]
    p.set({"n_pt_ref_rpm": 7700.0 * 1.01})  # raise the speed-load reference
    p.step(15.0)
    out = p.get(["n_pt_rpm", "power_mw"])
    assert out["n_pt_rpm"] == pytest.approx(7700.0)
    assert out["power_mw"] > p0 + 3.0


def test_load_steps_figures_helper_on_a_flat_run():
    prof = LoadProfile(((0.0, 0.6), (30.0, 0.6)), 30.0, (10.0, 15.0, 20.0))
    f = load_step_figures(run_loop(prof), prof)
    assert f["steady_error_pct"] < 0.01 and f["settling_1_s"] == 0.0


def test_bad_input():
    with pytest.raises(ConfigError, match="sampling time"):
        GtControllerSettings(period_s=1.0)
    with pytest.raises(ConfigError, match="whole number"):
        parse_sampling("53,x")
    with pytest.raises(ConfigError, match=r"5 \.\. 500"):
        parse_sampling("1000")
    assert parse_sampling("53, 75,102") == [53, 75, 102]
    with pytest.raises(OperatingPointError, match="outside"):
        trim(m.make_params(), 40.0)
    with pytest.raises(ConfigError, match="unknown gas-turbine parameter"):
        m.make_params(foo=1.0)
