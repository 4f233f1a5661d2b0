"""The engine kernel's contract, robustness, dead times and sensor dynamics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant import signals
from plant.errors import UnknownNameError
from plant.models import engine as E
from plant.models import presets
from plant.models.airpath import init_state


def test_api_constants():
    assert E.PRESET_NAMES == ("hd-12.7", "pc-2.0")
    assert (E.N_U, E.U_FUEL, E.U_SOI, E.U_RAIL, E.U_EGR, E.U_VGT) == (5, 0, 1, 2, 3, 4)
    assert len(E.Y_NAMES) == E.N_Y == len(set(E.Y_NAMES))
    for i, name in enumerate(E.Y_NAMES):
        assert getattr(E, "Y_" + name.upper()) == i
    measured = (
        "torque_nm",
        "fuel_kg_h",
        "bsfc_g_kwh",
        "power_kw",
        "nox_g_h",
        "nox_ppm",
        "soot_g_h",
        "soot_mg_m3",
        "t_exh_c",
        "pcp_bar",
        "turbo_krpm",
        "lambda",
        "egr_rate_pct",
        "p_boost_bar",
        "p_exh_bar",
    )
    assert E.Y_NAMES[: len(measured)] == measured
    assert all(name in signals.BY_NAME for name in measured)
    assert set(E.NOISE_STD) <= {*measured, "t_coolant_c"}  # coolant: last outputs (thermal)
    assert E.Y_NAMES[-2:] == ("t_coolant_c", "t_oil_c")
    assert all(a >= 0 and r >= 0 for a, r in E.NOISE_STD.values())


def test_param_index_is_contiguous_and_named():
    idx = E.PARAM_INDEX
    covered = [v for k, v in idx.items() if k not in ("fmax_n", "fmax_q")]
    covered += list(range(idx["fmax_n"], idx["fmax_n"] + presets.N_FMAX))
    covered += list(range(idx["fmax_q"], idx["fmax_q"] + presets.N_FMAX))
    assert sorted(covered) == list(range(presets.N_P))  # every slot named exactly once
    for name, i in idx.items():
        assert getattr(presets, "P_" + name.upper()) == i
    for required in (
        "j_e",
        "idle_rpm",
        "n_min",
        "n_max",
        "lambda_min",
        "pcp_max",
        "turbo_krpm_max",
        "soi_nom",
        "rail_nom",
    ):
        assert required in idx


@pytest.mark.parametrize("name", E.PRESET_NAMES)
def test_presets_are_finite_and_fresh(name):
    p = E.preset(name)
    assert p.dtype == np.float64 and p.shape == (presets.N_P,)
    assert np.all(np.isfinite(p))
    p[0] = -1.0
    assert E.preset(name)[0] > 0  # a fresh copy every call


def test_hd_preset_is_the_published_set():
    p = E.preset("hd-12.7")
    ix = E.PARAM_INDEX
    published = {
        "v_d": 0.0127,
        "n_cyl": 6,
        "r_c": 17,
        "v_im": 0.022,
        "v_em": 0.02,
        "eta_igch": 0.6894,
        "eta_sc": 1.1015,
        "a_vgtmax": 8.4558e-4,
        "j_t": 2.0e-4,
        "c_fr1": 0.972722756898463,
        "q_c12": -2.48232013831700,
        "k_egr": 1.8,
        "tau_dvgt": 0.04,
        "eta_cmax": 0.7364,
        "c_m2": 2769.2,
    }
    for k, v in published.items():
        assert p[ix[k]] == v, k


def test_unknown_preset_lists_names():
    with pytest.raises(UnknownNameError) as ei:
        E.preset("v8-diesel")
    assert "hd-12.7" in str(ei.value) and "pc-2.0" in str(ei.value)
    assert isinstance(ei.value, KeyError) and isinstance(ei.value, ValueError)


@pytest.mark.parametrize("name", E.PRESET_NAMES)
def test_random_abuse_never_nan_or_runaway(name):
    """Random speeds (incl. 0), fuel (incl. 0 and above full load), out-of-range actuators,
    both methods, at 1 ms: always finite and bounded."""
    rng = np.random.default_rng(7)
    p = E.preset(name)
    ix = E.PARAM_INDEX
    n_max = p[ix["n_max"]]
    q_max = p[ix["fmax_q"] : ix["fmax_q"] + presets.N_FMAX].max()
    x = init_state(p, 800.0)
    y = np.empty(E.N_Y)
    for seg in range(120):
        n = 0.0 if seg % 9 == 0 else float(rng.uniform(0.3, 1.1) * n_max)
        fuel = 0.0 if seg % 4 == 0 else float(rng.uniform(0.0, 1.3 * q_max))
        u = np.array(
            [
                fuel,
                rng.uniform(-30, 40),
                rng.uniform(-100, 4000),
                rng.uniform(-20, 130),
                rng.uniform(-20, 130),
            ]
        )
        for _ in range(int(rng.integers(20, 300))):
            E.engine_step(x, u, n, p, 1e-3, int(seg % 2), y)
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(y)), (seg, n, u)
        assert 0.2e5 <= x[E.X_PIM] < 8e5 and 0.2e5 <= x[E.X_PEM] < 15e5
        assert y[E.Y_TURBO_KRPM] < 400 and 0 <= y[E.Y_LAMBDA] <= 20
        assert 0 <= y[E.Y_EGR_POS_PCT] <= 100 and 20 <= y[E.Y_VGT_POS_PCT] <= 100


@pytest.mark.parametrize("name", E.PRESET_NAMES)
def test_motoring_torque_is_negative_and_grows_with_speed(name):
    p = E.preset(name)
    tq = []
    for n in (800.0, 1500.0):
        x = init_state(p, n, 0.0)
        u = np.array([0.0, 4.0, p[E.PARAM_INDEX["rail_nom"]], 0.0, 100.0])
        y = np.empty(E.N_Y)
        for _ in range(2000):
            E.engine_step(x, u, n, p, 1e-3, 0, y)
        assert y[E.Y_LAMBDA] == 20.0 and y[E.Y_FUEL_KG_H] == 0.0
        assert y[E.Y_NOX_TRUE_G_H] == 0.0 and y[E.Y_BSFC_G_KWH] == 0.0
        tq.append(y[E.Y_TORQUE_NM])
    assert tq[0] < 0 and tq[1] < tq[0]


def test_fuel_steps_settle_and_follow_speed_ramp():
    p = E.preset("pc-2.0")
    x = init_state(p, 800.0, 3.0)
    y = np.empty(E.N_Y)
    u = np.array([3.0, 4.0, 500.0, 30.0, 40.0])
    n = 800.0
    for k in range(6000):  # ramp to 3000 rpm with fuel steps 3 -> 60 -> 0 -> 30 mg
        n = min(3000.0, 800.0 + k * 0.5)
        u[E.U_FUEL] = (3.0, 60.0, 0.0, 30.0)[k // 1500]
        E.engine_step(x, u, n, p, 1e-3, 0, y)
        assert math.isfinite(y[E.Y_TORQUE_NM])
    assert 100 < y[E.Y_TORQUE_NM] < 250


def _steady_x(p, n, fuel, egr, vgt):
    x = init_state(p, n, fuel, egr, vgt)
    u = np.array([fuel, p[E.PARAM_INDEX["soi_nom"]], p[E.PARAM_INDEX["rail_nom"]], egr, vgt])
    return x, u


def test_vgt_dead_time_then_lag():
    p = E.preset("pc-2.0")
    x, u = _steady_x(p, 2000.0, 30.0, 0.0, 70.0)
    y = np.empty(E.N_Y)
    u[E.U_VGT] = 30.0
    pos = []
    for _ in range(200):
        E.engine_step(x, u, 2000.0, p, 1e-3, 0, y)
        pos.append(y[E.Y_VGT_POS_PCT])
    d = round(p[E.PARAM_INDEX["tau_dvgt"]] / 1e-3)
    assert pos[d - 2] == pytest.approx(70.0)  # nothing moves within the dead time
    assert pos[d + 2] < 70.0
    tau = p[E.PARAM_INDEX["tau_vgt"]]
    k63 = d + round(tau / 1e-3)
    assert pos[k63] == pytest.approx(70.0 - 40.0 * (1 - math.exp(-1)), abs=1.5)


def test_egr_actuator_overshoots():
    """u_egr = K u1 - (K-1) u2 with two lags gives the valve's overshoot."""
    p = E.preset("hd-12.7")
    x, u = _steady_x(p, 1500.0, 100.0, 0.0, 60.0)
    y = np.empty(E.N_Y)
    u[E.U_EGR] = 40.0
    pos = []
    for _ in range(1500):
        E.engine_step(x, u, 1500.0, p, 1e-3, 0, y)
        pos.append(y[E.Y_EGR_POS_PCT])
    pos = np.array(pos)
    assert pos[:60].max() == 0.0  # 65 ms dead time
    assert pos.max() > 44.0 and pos[-1] == pytest.approx(40.0, abs=0.1)


def test_exhaust_temperature_sensor_lags_seconds():
    p = E.preset("pc-2.0")
    x, u = _steady_x(p, 2000.0, 20.0, 0.0, 60.0)
    y = np.empty(E.N_Y)
    E.engine_outputs(x, u, 2000.0, p, y)
    t0 = y[E.Y_T_EXH_C]
    assert t0 == pytest.approx(y[E.Y_T_EXH_TRUE_C])  # settled sensor at the start
    u[E.U_FUEL] = 45.0
    meas, true = [], []
    for _ in range(20000):
        E.engine_step(x, u, 2000.0, p, 1e-3, 0, y)
        meas.append(y[E.Y_T_EXH_C])
        true.append(y[E.Y_T_EXH_TRUE_C])
    meas, true = np.array(meas), np.array(true)
    rise = true[-1] - t0
    assert rise > 100
    # the truth is (nearly) there after 1 s, the sensor well below
    assert true[1000] - t0 > 0.8 * rise
    assert meas[1000] - t0 < 0.4 * rise
    tau = p[E.PARAM_INDEX["tau_s_texh"]]
    assert 3.0 <= tau <= 5.0
    k63 = int(np.argmax(meas - t0 > 0.632 * rise))
    assert 0.8 * tau < k63 * 1e-3 < 1.6 * tau
    assert meas[-1] == pytest.approx(true[-1], abs=0.02 * rise)


def test_outputs_are_consistent():
    p = E.preset("pc-2.0")
    x, u = _steady_x(p, 2500.0, 35.0, 10.0, 50.0)
    y = np.empty(E.N_Y)
    E.engine_outputs(x, u, 2500.0, p, y)
    assert y[E.Y_POWER_KW] == pytest.approx(y[E.Y_TORQUE_NM] * 2500 * math.pi / 30 / 1000)
    assert y[E.Y_FUEL_KG_H] == pytest.approx(35e-6 * 2500 * 4 / 120 * 3600)
    assert y[E.Y_BSFC_G_KWH] == pytest.approx(y[E.Y_FUEL_KG_H] * 1000 / y[E.Y_POWER_KW])
    assert y[E.Y_TURBO_KRPM] == pytest.approx(x[E.X_WT] * 30 / math.pi / 1000)
    assert y[E.Y_P_BOOST_BAR] == pytest.approx(x[E.X_PIM] / 1e5)
    for meas, true in (
        (E.Y_NOX_G_H, E.Y_NOX_TRUE_G_H),
        (E.Y_SOOT_MG_M3, E.Y_SOOT_TRUE_MG_M3),
        (E.Y_LAMBDA, E.Y_LAMBDA_TRUE),
        (E.Y_T_EXH_C, E.Y_T_EXH_TRUE_C),
    ):
        assert y[meas] == pytest.approx(y[true])


def test_deterministic():
    p = E.preset("pc-2.0")
    runs = []
    for _ in range(2):
        x = init_state(p, 1500.0, 20.0, 20.0, 50.0)
        u = np.array([20.0, 3.0, 900.0, 20.0, 50.0])
        y = np.empty(E.N_Y)
        out = []
        for k in range(500):
            u[E.U_FUEL] = 20.0 + 20.0 * (k > 100)
            E.engine_step(x, u, 1500.0, p, 1e-3, 1, y)
            out.append(y.copy())
        runs.append(np.array(out))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_step_length_other_than_1ms_keeps_dead_time():
    p = E.preset("hd-12.7")
    x, u = _steady_x(p, 1500.0, 100.0, 0.0, 60.0)
    y = np.empty(E.N_Y)
    u[E.U_VGT] = 30.0
    t = 0.0
    moved_at = None
    while t < 0.1:
        E.engine_step(x, u, 1500.0, p, 5e-4, 0, y)
        t += 5e-4
        if moved_at is None and y[E.Y_VGT_POS_PCT] < 59.99:
            moved_at = t
    assert moved_at is not None and 0.04 <= moved_at <= 0.043


def test_published_divergence_case_stays_bounded():
    """Reference: without the saturations the published model diverged at 800 rpm / 20 mg
    (26 bar, 480 krpm). From the authors' initial state it must settle sensibly."""
    p = E.preset("hd-12.7")
    pamb = p[E.PARAM_INDEX["p_amb"]]
    u = np.array([20.0, 4.0, 1500.0, 0.0, 100.0])
    x = E.make_state(p, pamb, pamb, 0.2314, 0.2314, 5236.0, 0.0, 100.0, u, 800.0)
    y = np.empty(E.N_Y)
    peak_p = peak_t = 0.0
    for _ in range(20000):
        E.engine_step(x, u, 800.0, p, 1e-3, 0, y)
        peak_p = max(peak_p, y[E.Y_P_EXH_TRUE_BAR], y[E.Y_P_BOOST_TRUE_BAR])
        peak_t = max(peak_t, y[E.Y_TURBO_KRPM])
    assert peak_p < 1.5 and peak_t < 60.0
    assert 1.0 < y[E.Y_P_BOOST_TRUE_BAR] < 1.2 and y[E.Y_TORQUE_NM] > 50.0
