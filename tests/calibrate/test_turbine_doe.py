"""Transient DoE of the gas turbine's governor gains: design, models, optimum, labels."""

from __future__ import annotations

import pytest

from calibrate.turbine_doe import export, responses, run_gain_doe
from plant.ecu.formats import load_file
from plant.errors import ConfigError
from plant.gasturbine.controller import settings_from_labels


def test_gain_doe_finds_faster_gains_inside_the_limits(tmp_path):
    res = run_gain_doe(n_points=10, sampling_ms=75)
    assert len(res.table) == 10
    assert 20.0 <= res.best["gov_kp"] <= 60.0 and 10.0 <= res.best["gov_ki"] <= 40.0
    # the check run confirms the models within a tick-scale tolerance
    assert res.measured["settling_s"] == pytest.approx(res.predicted["settling_s"], abs=0.6)
    assert res.measured["af_pct"] <= res.limits["af_max_pct"] + 0.3
    assert res.measured["overshoot_pct"] <= res.limits["overshoot_max_pct"] + 0.1
    # better than the reference gains (40 / 30) at the same sampling time
    assert res.measured["settling_s"] < responses(40.0, 30.0, 75)["settling_s"]
    path = export(res, tmp_path / "gains.dcm")
    cal = load_file(path)
    assert cal.value("GT_Gov_Kp") == pytest.approx(res.best["gov_kp"])
    s = settings_from_labels({n: cal.value(n) for n in cal.names()})
    assert s.kp == pytest.approx(res.best["gov_kp"]) and s.period_s == pytest.approx(0.075)


def test_gain_doe_refuses_bad_input():
    with pytest.raises(ConfigError, match="n_points"):
        run_gain_doe(n_points=4)
    with pytest.raises(ConfigError, match="none of the gas-turbine controller labels"):
        settings_from_labels({"SOI_Main_KF": 1.0})
