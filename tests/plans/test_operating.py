"""Operating points: explicit, grid, and clustered from a drive cycle by dwell time."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from plans.operating import cycle_points, explicit_points, from_trace, grid_points
from plant.errors import ConfigError, PlanError


def _dwell_series(seed: int = 0):
    """Synthetic cycle: long dwells at three points, short ramps between, idle phases."""
    rng = np.random.default_rng(seed)
    segs = [
        ((800, 0), 60),
        ((1500, 80), 300),
        ((2500, 200), 100),
        ((800, 0), 40),
        ((3200, 120), 50),
    ]
    speed, torque = [], []
    last = (800.0, 0.0)
    for (s, t), dur in segs:
        ramp = np.linspace(0, 1, 10, endpoint=False)
        speed += list(last[0] + (s - last[0]) * ramp)
        torque += list(last[1] + (t - last[1]) * ramp)
        speed += list(s + rng.normal(0, 15, dur))
        torque += list(t + rng.normal(0, 3, dur))
        last = (s, t)
    time = np.arange(len(speed), dtype=float)
    return time, np.array(speed), np.array(torque)


def test_cycle_points_sit_where_the_cycle_dwells():
    t, s, q = _dwell_series()
    ops = cycle_points(t, s, q, 3, min_torque_nm=20.0, seed=1)
    assert ops.columns.tolist() == ["op_id", "speed_rpm", "torque_nm", "weight"]
    assert ops["weight"].sum() == pytest.approx(1.0)
    expected = np.array([[1500, 80], [2500, 200], [3200, 120]])
    np.testing.assert_allclose(ops[["speed_rpm", "torque_nm"]].to_numpy(), expected, rtol=0.05)
    # weights follow dwell time 300 : 100 : 50 (ramps add a little)
    np.testing.assert_allclose(ops["weight"], np.array([300, 100, 50]) / 450, atol=0.03)
    assert ops["weight"].iloc[0] > ops["weight"].iloc[1] > ops["weight"].iloc[2]


def test_cycle_points_uneven_sampling_weights_by_time():
    # 1 s samples at A for 100 s; 10 s samples at B for 100 s -> equal dwell, unequal counts
    ta = np.arange(0, 100, 1.0)
    tb = 100 + np.arange(0, 100, 10.0)
    t = np.concatenate([ta, tb])
    s = np.concatenate([np.full(ta.size, 1200.0), np.full(tb.size, 2800.0)])
    q = np.concatenate([np.full(ta.size, 50.0), np.full(tb.size, 180.0)])
    ops = cycle_points(t, s, q, 2, seed=0)
    np.testing.assert_allclose(ops["weight"], [0.5, 0.5], atol=0.01)


def test_cycle_points_reproducible_and_from_trace():
    t, s, q = _dwell_series(3)
    a = cycle_points(t, s, q, 4, seed=7)
    b = from_trace(pd.DataFrame({"time_s": t, "speed_rpm": s, "torque_nm": q}), 4, seed=7)
    pd.testing.assert_frame_equal(a, b)


@pytest.mark.parametrize(
    "args, match",
    [
        (([0, 1, 1], [1, 2, 3], [1, 2, 3], 1), "not strictly increasing"),
        (([0, 1], [1, 2, 3], [1, 2, 3], 1), "lengths differ"),
        (([0, 1, 2], [1, np.nan, 3], [1, 2, 3], 1), "NaN"),
        (([0, 1, 2], [1000, 1000, 1000], [10, 10, 10], 2), "only 1 distinct"),
    ],
)
def test_cycle_points_bad_series(args, match):
    with pytest.raises(PlanError, match=match):
        cycle_points(*args)


def test_explicit_and_grid():
    ops = explicit_points(
        [{"speed_rpm": 1000, "torque_nm": 10, "weight": 3}, {"speed_rpm": 2000, "torque_nm": 10}]
    )
    np.testing.assert_allclose(ops["weight"], [0.75, 0.25])
    g = grid_points([1000, 2000, 3000], [50, 100])
    assert len(g) == 6 and g["weight"].sum() == pytest.approx(1)
    assert g["op_id"].tolist() == list(range(6))
    with pytest.raises(ConfigError, match="duplicate"):
        explicit_points([{"speed_rpm": 1000, "torque_nm": 10}] * 2)
    with pytest.raises(ConfigError, match="no operating points"):
        explicit_points([])
