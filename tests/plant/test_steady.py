"""plant.steady_state: torque held, clear errors, clamping, noise, baseline defaults."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

import plant
from plant import signals
from plant.ecu import baseline
from plant.errors import (
    FormatError,
    OperatingPointError,
    SignalError,
    UnknownNameError,
)
from plant.models import engine as E
from plant.models.airpath import init_state, solve_air_path
from plant.models.steady import RESULT_SIGNALS, steady_state
from plant.tools import baseline_gen


def test_exposed_as_plant_steady_state():
    assert plant.steady_state is steady_state


@pytest.mark.parametrize(
    ("model", "n", "tq"),
    [
        ("pc-2.0", 800.0, 0.0),
        ("pc-2.0", 1500.0, 31.8),
        ("pc-2.0", 2000.0, 250.0),
        ("pc-2.0", 4000.0, 260.0),
        ("hd-12.7", 1200.0, 1200.0),
        ("hd-12.7", 1800.0, 600.0),
        ("pc-2.0", 2500.0, -20.0),
    ],
)
def test_torque_is_held(model, n, tq):
    r = steady_state(model, speed_rpm=n, torque_nm=tq)
    assert abs(r["torque_nm"] - tq) < 0.1
    assert set(RESULT_SIGNALS) | {"clamped"} == set(r)
    assert r["clamped"] == []
    for name in RESULT_SIGNALS:
        assert math.isfinite(r[name]), name
        assert name in signals.BY_NAME
    # fuel and fuel flow agree, and more torque needs more fuel
    p = E.preset(model)
    ncyl = p[E.PARAM_INDEX["n_cyl"]]
    assert r["fuel_kg_h"] == pytest.approx(r["fuel_mg"] * 1e-6 * n * ncyl / 120 * 3600)
    r2 = steady_state(model, speed_rpm=n, torque_nm=tq + 20.0)
    assert r2["fuel_mg"] > r["fuel_mg"]


def test_fuel_mode_and_torque_mode_agree():
    r = steady_state("pc-2.0", speed_rpm=2200.0, torque_nm=180.0)
    r2 = steady_state(
        "pc-2.0",
        speed_rpm=2200.0,
        fuel_mg=r["fuel_mg"],
        soi_deg=r["soi_deg"],
        rail_bar=r["rail_bar"],
        egr_pct=r["egr_pct"],
        vgt_pct=r["vgt_pct"],
    )
    assert r2["torque_nm"] == pytest.approx(180.0, abs=1e-3)
    assert r2["nox_g_h"] == pytest.approx(r["nox_g_h"], rel=1e-6)


def test_defaults_come_from_baseline():
    b = baseline.settings("pc-2.0", 1750.0, 120.0)
    r = steady_state("pc-2.0", speed_rpm=1750.0, torque_nm=120.0)
    for k, v in b.items():
        assert r[k] == pytest.approx(v)
    r = steady_state("pc-2.0", speed_rpm=1750.0, torque_nm=120.0, egr_pct=0.0)
    assert r["egr_pct"] == 0.0 and r["vgt_pct"] == pytest.approx(b["vgt_pct"])


def test_equilibrium_is_where_the_dynamic_model_settles():
    r = steady_state("pc-2.0", speed_rpm=2000.0, torque_nm=150.0)
    p = E.preset("pc-2.0")
    u = np.array([r["fuel_mg"], r["soi_deg"], r["rail_bar"], r["egr_pct"], r["vgt_pct"]])
    x = init_state(p, 1000.0, 5.0, 0.0, 100.0)  # far away
    y = np.empty(E.N_Y)
    for _ in range(25000):
        E.engine_step(x, u, 2000.0, p, 1e-3, 0, y)
    for name in ("torque_nm", "p_boost_bar", "p_exh_bar", "turbo_krpm", "lambda", "nox_g_h"):
        assert y[E.Y_INDEX[name]] == pytest.approx(r[name], rel=2e-3), name


def test_unreachable_torque_names_the_maximum():
    with pytest.raises(OperatingPointError) as ei:
        steady_state("pc-2.0", speed_rpm=1000.0, torque_nm=900.0)
    msg = str(ei.value)
    assert "900.0 Nm" in msg and "1000 rpm" in msg and "maximum" in msg
    tmax = float(msg.split("maximum there is ")[1].split(" Nm")[0])
    assert 150.0 < tmax < 400.0
    # the stated maximum is reachable, a little more is not
    r = steady_state("pc-2.0", speed_rpm=1000.0, torque_nm=tmax - 0.5)
    assert abs(r["torque_nm"] - (tmax - 0.5)) < 0.1
    with pytest.raises(OperatingPointError):
        steady_state("pc-2.0", speed_rpm=1000.0, torque_nm=tmax + 1.0)
    assert isinstance(ei.value, ValueError)


def test_torque_below_motoring_is_refused():
    with pytest.raises(OperatingPointError, match="motoring"):
        steady_state("pc-2.0", speed_rpm=3000.0, torque_nm=-500.0)


@pytest.mark.parametrize(
    "name", ["speed_rpm", "torque_nm", "soi_deg", "rail_bar", "egr_pct", "vgt_pct"]
)
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_input_names_the_signal(name, bad):
    kw = {"speed_rpm": 2000.0, "torque_nm": 100.0, name: bad}
    with pytest.raises(SignalError) as ei:
        steady_state("pc-2.0", **kw)
    assert ei.value.signal == name and name in str(ei.value)


def test_fuel_nan_and_non_numbers_refused():
    with pytest.raises(SignalError, match="fuel_mg"):
        steady_state("pc-2.0", speed_rpm=2000.0, fuel_mg=float("nan"))
    with pytest.raises(SignalError, match="rail_bar"):
        steady_state("pc-2.0", speed_rpm=2000.0, torque_nm=50.0, rail_bar="high")


def test_exactly_one_of_torque_and_fuel():
    with pytest.raises(SignalError):
        steady_state("pc-2.0", speed_rpm=2000.0)
    with pytest.raises(SignalError):
        steady_state("pc-2.0", speed_rpm=2000.0, torque_nm=10.0, fuel_mg=10.0)


def test_unknown_preset_lists_valid_ones():
    with pytest.raises(UnknownNameError) as ei:
        steady_state("pc-1.6", speed_rpm=2000.0, torque_nm=100.0)
    assert "hd-12.7" in str(ei.value) and "pc-2.0" in str(ei.value)


def test_out_of_range_inputs_are_clamped_and_reported(caplog):
    with caplog.at_level(logging.WARNING, logger="plant.models.steady"):
        r = steady_state(
            "pc-2.0",
            speed_rpm=2000.0,
            torque_nm=100.0,
            egr_pct=140.0,
            vgt_pct=5.0,
            soi_deg=45.0,
            rail_bar=5000.0,
        )
    assert set(r["clamped"]) == {"egr_pct", "vgt_pct", "soi_deg", "rail_bar"}
    assert r["egr_pct"] == 100.0 and r["vgt_pct"] == 20.0
    p = E.preset("pc-2.0")
    assert r["soi_deg"] == p[E.PARAM_INDEX["soi_max"]]
    assert r["rail_bar"] == p[E.PARAM_INDEX["rail_max"]]
    assert all(math.isfinite(r[k]) for k in RESULT_SIGNALS)
    assert abs(r["torque_nm"] - 100.0) < 0.1
    assert "egr_pct" in caplog.text and "clamped" in caplog.text


def test_speed_and_fuel_clamped_to_envelope():
    p = E.preset("pc-2.0")
    r = steady_state("pc-2.0", speed_rpm=9000.0, fuel_mg=500.0)
    assert r["speed_rpm"] == p[E.PARAM_INDEX["n_max"]]
    assert set(r["clamped"]) == {"speed_rpm", "fuel_mg"}
    assert r["fuel_mg"] < 100.0
    r = steady_state("pc-2.0", speed_rpm=100.0, fuel_mg=-3.0)
    assert r["speed_rpm"] == p[E.PARAM_INDEX["n_min"]] and r["fuel_mg"] == 0.0
    assert r["lambda"] == 20.0


def test_noise_is_seeded_and_small():
    a = steady_state("pc-2.0", speed_rpm=2000.0, torque_nm=150.0, noise=True, seed=11)
    b = steady_state("pc-2.0", speed_rpm=2000.0, torque_nm=150.0, noise=True, seed=11)
    c = steady_state("pc-2.0", speed_rpm=2000.0, torque_nm=150.0, noise=True, seed=12)
    t = steady_state("pc-2.0", speed_rpm=2000.0, torque_nm=150.0)
    assert a == b
    assert a != c
    for name, (ab, rel) in E.NOISE_STD.items():
        if name not in t:  # t_coolant_c: dynamic only (warm-up model)
            continue
        sd = ab + rel * abs(t[name])
        assert abs(a[name] - t[name]) < 6 * sd + 1e-12, name
    assert any(a[n] != t[n] for n in E.NOISE_STD if n in t)
    assert a["fuel_mg"] == t["fuel_mg"]  # the set-points are not noisy


def test_solve_air_path_none_when_stopped():
    p = E.preset("pc-2.0")
    assert solve_air_path(p, 0.0, np.array([0.0, 4.0, 1400.0, 0.0, 100.0])) is None
    x = init_state(p, 0.0)  # falls back to ambient manifolds
    assert x[E.X_PIM] == pytest.approx(p[E.PARAM_INDEX["p_amb"]])


def test_baseline_tables_shape_and_units():
    for model in baseline.PRESETS:
        t = baseline.baseline_tables(model)
        shape = (t.speed_rpm.size, t.torque_nm.size)
        for k in ("soi_deg", "rail_bar", "egr_pct", "vgt_pct", "fuel_mg"):
            arr = getattr(t, k)
            assert arr.shape == shape and not arr.flags.writeable
        assert np.all(np.diff(t.speed_rpm) > 0) and np.all(np.diff(t.torque_nm) > 0)
        assert np.all((t.egr_pct >= 0) & (t.egr_pct <= 100))
        assert np.all((t.vgt_pct >= 20) & (t.vgt_pct <= 100))
        assert np.all(np.diff(t.fuel_mg, axis=1) >= -1e-9)  # more torque, more fuel
        assert t.full_load_fuel_mg.shape == t.speed_rpm.shape
        assert 1.0 < t.lambda_min < 1.5


def test_settings_bilinear_and_clamped():
    t = baseline.baseline_tables("pc-2.0")
    n0, n1 = t.speed_rpm[3], t.speed_rpm[4]
    q0, q1 = t.torque_nm[2], t.torque_nm[3]
    s = baseline.settings("pc-2.0", 0.5 * (n0 + n1), 0.5 * (q0 + q1))
    expect = 0.25 * (t.rail_bar[3, 2] + t.rail_bar[4, 2] + t.rail_bar[3, 3] + t.rail_bar[4, 3])
    assert s["rail_bar"] == pytest.approx(expect)
    lo = baseline.settings("pc-2.0", -100.0, -1000.0)
    assert lo["soi_deg"] == pytest.approx(t.soi_deg[0, 0])
    hi = baseline.settings("pc-2.0", 1e5, 1e5)
    assert hi["vgt_pct"] == pytest.approx(t.vgt_pct[-1, -1])
    with pytest.raises(SignalError):
        baseline.settings("pc-2.0", float("nan"), 10.0)
    with pytest.raises(UnknownNameError):
        baseline.settings("nope", 1000.0, 10.0)


def test_tables_from_dict_validates():
    d = {
        "model": "x",
        "speed_rpm": [1, 2],
        "torque_nm": [0, 1],
        "soi_deg": [[0, 0], [0, 0]],
        "rail_bar": [[0, 0], [0, 0]],
        "egr_pct": [[0, 0], [0, 0]],
        "vgt_pct": [[0, 0], [0, 0]],
        "fuel_mg": [[0, 0], [0]],
        "full_load_fuel_mg": [1, 1],
        "full_load_torque_nm": [1, 1],
        "lambda_min": 1.2,
        "idle_rpm": 800,
    }
    with pytest.raises(FormatError, match="fuel_mg"):
        baseline.tables_from_dict(d)
    d.pop("lambda_min")
    d["fuel_mg"] = [[0, 0], [0, 0]]
    with pytest.raises(FormatError, match="lambda_min"):
        baseline.tables_from_dict(d)


def test_shipped_tables_match_the_model():
    """Spot check: regenerating one full-load point reproduces the shipped table."""
    t = baseline.baseline_tables("pc-2.0")
    i = int(np.searchsorted(t.speed_rpm, 2000.0))
    r = steady_state(
        "pc-2.0",
        speed_rpm=float(t.speed_rpm[i]),
        fuel_mg=float(t.full_load_fuel_mg[i]),
        **baseline.settings("pc-2.0", float(t.speed_rpm[i]), 1e4),
    )
    assert r["torque_nm"] == pytest.approx(t.full_load_torque_nm[i], abs=0.05)


@pytest.mark.parametrize("model", baseline.PRESETS)
def test_shipped_baseline_is_what_the_generator_makes(model, tmp_path):
    """The committed JSON is not stale: regenerating it from the model gives the same tables,
    and the writer produces a loadable file."""
    data = baseline_gen.generate(model)
    t = baseline.baseline_tables(model)
    for k in ("soi_deg", "rail_bar", "egr_pct", "vgt_pct", "fuel_mg"):
        # (VGT from a bisection of resolution 80/2^14 %: a last-bit change may flip a step)
        atol = 1e-2 if k == "vgt_pct" else 2e-3
        np.testing.assert_allclose(np.array(data[k]), getattr(t, k), atol=atol, err_msg=k)
    np.testing.assert_allclose(data["full_load_torque_nm"], t.full_load_torque_nm, atol=2e-2)
    path = tmp_path / "b.json"
    baseline_gen.write_json(data, path)
    assert baseline.tables_from_dict(__import__("json").loads(path.read_text())).model == model
    assert list(tmp_path.iterdir()) == [path]  # no temp file left behind
