"""Steady-state gate against synthetic signals: noise, drift, slow channels, timeout."""

from __future__ import annotations

import numpy as np
import pytest

from bench.steady import Phase, SteadyStateDetector, Tolerance, window_stats
from plant.errors import ConfigError

TOL = {"speed_rpm": Tolerance(20.0, 5.0), "t_exh_c": Tolerance(5.0, 1.0)}


def _run(det, t, series):
    det.start(float(t[0]))
    for i, ti in enumerate(t):
        vals = {k: float(v[i]) for k, v in series.items()}
        vals["time_s"] = float(ti)
        det.update(float(ti), vals)
        if det.finished:
            return float(ti)
    return None


def _det(**kw):
    args = dict(settle_s=1.0, window_s=2.0, measure_s=1.0, timeout_s=20.0)
    args.update(kw)
    return SteadyStateDetector(TOL, **args)


def test_window_stats_range_and_slope():
    t = np.linspace(0, 2, 201)
    y = np.column_stack([3.0 * t + 1.0, np.sin(t)])
    rng, slope = window_stats(t, y)
    assert rng[0] == pytest.approx(6.0)
    assert slope[0] == pytest.approx(3.0)
    assert rng[1] == pytest.approx(1.0, abs=1e-5)


def test_noisy_constant_is_measured_with_mean_and_spread():
    rng = np.random.default_rng(1)
    t = np.arange(0, 20, 0.01)
    speed = 2000 + rng.normal(0, 2.0, t.size)
    texh = 450 + rng.normal(0, 0.5, t.size)
    det = _det()
    t_end = _run(det, t, {"speed_rpm": speed, "t_exh_c": texh})
    res = det.result()
    assert res.stable and det.phase is Phase.DONE
    # settle + window + measure, nothing earlier
    assert t_end == pytest.approx(4.0, abs=0.15)
    assert res.means["speed_rpm"] == pytest.approx(2000, abs=1.0)
    assert res.means["t_exh_c"] == pytest.approx(450, abs=0.3)
    assert res.spreads["speed_rpm"] == pytest.approx(2.0, rel=0.3)
    assert res.evidence["window"]["t_exh_c"]["range"] <= 5.0
    assert res.evidence["samples"] >= 99


def test_slow_exhaust_temperature_delays_measurement_until_it_settles():
    # first-order exhaust temperature approaching 500 C with tau = 4 s: slope < 1 C/s after
    # t = tau*ln(100/(4*1)) ~ 12.9 s when starting 100 C away; range over 2 s < 5 C later.
    t = np.arange(0, 60, 0.01)
    texh = 500 - 100 * np.exp(-t / 4.0)
    det = _det(timeout_s=60.0)
    t_end = _run(det, t, {"speed_rpm": np.full(t.size, 1500.0), "t_exh_c": texh})
    res = det.result()
    assert res.stable
    w = res.evidence["window"]["t_exh_c"]
    assert w["range"] <= 5.0 and abs(w["slope_per_s"]) <= 1.0
    # no measurement before the drift was within tolerance over the whole window
    start_ok = 4.0 * np.log(100 * (1 - np.exp(-2 / 4.0)) / 5.0)  # range over 2 s below 5
    assert t_end >= start_ok + 2.0 + 1.0 - 0.1
    assert res.means["t_exh_c"] == pytest.approx(500, abs=3.0)


def test_persistent_drift_is_unstable_and_never_measured():
    t = np.arange(0, 15, 0.01)
    texh = 400 + 2.0 * t  # 2 C/s, above the 1 C/s slope tolerance for ever
    det = _det(timeout_s=10.0)
    t_end = _run(det, t, {"speed_rpm": np.full(t.size, 1500.0), "t_exh_c": texh})
    res = det.result()
    assert not res.stable and det.phase is Phase.UNSTABLE
    assert res.means == {}
    assert t_end == pytest.approx(10.0, abs=0.02)
    assert "t_exh_c" in res.evidence["reason"]


def test_noise_above_tolerance_is_unstable():
    rng = np.random.default_rng(3)
    t = np.arange(0, 12, 0.01)
    speed = 2000 + rng.normal(0, 10.0, t.size)  # max-min over 2 s >> 20 rpm
    det = _det(timeout_s=10.0)
    _run(det, t, {"speed_rpm": speed, "t_exh_c": np.full(t.size, 400.0)})
    assert not det.result().stable
    assert "speed_rpm" in det.result().evidence["reason"]


def test_drift_starting_during_measuring_window_restarts_the_gate():
    t = np.arange(0, 30, 0.01)
    texh = np.full(t.size, 400.0)
    # steady window complete at 3 s; a ramp of 3 C/s from 3.2 s to 6 s, then constant
    ramp = (t > 3.2) & (t < 6.0)
    texh[ramp] += 3.0 * (t[ramp] - 3.2)
    texh[t >= 6.0] += 3.0 * (6.0 - 3.2)
    det = _det()
    t_end = _run(det, t, {"speed_rpm": np.full(t.size, 1500.0), "t_exh_c": texh})
    res = det.result()
    assert res.stable
    assert res.evidence["restarts"] >= 1
    # the measurement only covers the new plateau
    assert res.means["t_exh_c"] == pytest.approx(400 + 3.0 * 2.8, abs=0.01)
    assert t_end >= 6.0 + 1.0


def test_extra_check_blocks_measurement():
    t = np.arange(0, 8, 0.01)
    det = _det(timeout_s=6.0, extra_check=lambda v: "torque off target")
    _run(det, t, {"speed_rpm": np.full(t.size, 1500.0), "t_exh_c": np.full(t.size, 400.0)})
    assert not det.result().stable
    assert "torque off target" in det.result().evidence["reason"]


@pytest.mark.parametrize("kw", [dict(window_s=0.0), dict(timeout_s=2.0), dict(measure_s=-1)])
def test_bad_settings_refused(kw):
    with pytest.raises(ConfigError):
        _det(**kw)


def test_bad_tolerance_and_missing_channel():
    with pytest.raises(ConfigError):
        Tolerance(0.0, 1.0)
    det = _det(settle_s=0.0)
    det.start(0.0)
    with pytest.raises(ConfigError, match="t_exh_c"):
        det.update(0.1, {"speed_rpm": 1.0})
