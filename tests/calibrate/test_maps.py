"""Map filling: exactness on planes, bounds and clamping report, smoothness, shape limits."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from calibrate.maps import bending_matrix, fill_map, fill_maps, interpolation_matrix, to_calibration
from plant.errors import ConfigError

X_BP = [1000.0, 1500.0, 2500.0, 4000.0]
Y_BP = [0.0, 100.0, 200.0, 300.0]


@pytest.fixture(scope="module")
def ops():
    rng = np.random.default_rng(0)
    return rng.uniform(1000, 4000, 14), rng.uniform(20, 280, 14)


def plane(sp, tq):
    return 2.0 + 0.001 * sp + 0.01 * tq


def test_plane_is_reproduced(ops):
    sp, tq = ops
    m = fill_map(sp, tq, plane(sp, tq), X_BP, Y_BP, bounds=(0, 20), smoothing=1e-2)
    gx, gy = np.meshgrid(X_BP, Y_BP)
    np.testing.assert_allclose(m.values, plane(gx, gy), atol=1e-4)
    assert m.values.shape == (len(Y_BP), len(X_BP))
    assert np.abs(m.residuals).max() < 1e-4
    assert m.clamped == []


def test_interpolation_matches_bilinear_lookup():
    B = interpolation_matrix(
        np.array(X_BP), np.array(Y_BP), np.array([1250.0, 5000.0]), np.array([50.0, -10.0])
    )
    z = np.arange(16.0)
    # (1250, 50): halfway between columns 0,1 and rows 0,1
    assert B[0] @ z == pytest.approx(np.mean([0, 1, 4, 5]))
    # outside the axes: clamped to the corner (x = 4000, y = 0)
    assert B[1] @ z == pytest.approx(3.0)
    np.testing.assert_allclose(B.sum(axis=1), 1.0)


def test_bounds_honoured_and_clamping_reported(ops):
    sp, tq = ops
    m = fill_map(
        sp,
        tq,
        plane(sp, tq),
        X_BP,
        Y_BP,
        bounds=(0, 6),
        smoothing=1e-3,
        factor="soi_deg",
        label="SOI_Main_KF",
    )
    assert m.values.max() <= 6.0 + 1e-12 and m.values.min() >= 0
    assert m.clamped, "cells beyond the bound must be reported"
    for c in m.clamped:
        assert c["bound"] == "high" and c["unclamped"] > 6.0
        assert c["value"] <= 6.0 + 1e-12 and c["value"] < c["unclamped"]
        assert c["label"] == "SOI_Main_KF" and c["speed_rpm"] in X_BP


def test_smoothing_trades_fit_for_smoothness(ops):
    sp, tq = ops
    rough = plane(sp, tq) + np.sin(sp / 150.0)
    energy = []
    misfit = []
    bend = bending_matrix(np.array(X_BP), np.array(Y_BP))
    for lam in (1e-6, 1e-2, 1.0):
        m = fill_map(sp, tq, rough, X_BP, Y_BP, bounds=(-10, 30), smoothing=lam)
        energy.append(float(np.sum((bend @ m.values.ravel()) ** 2)))
        misfit.append(float(np.sum(m.residuals**2)))
    assert energy[0] > energy[1] > energy[2]
    assert misfit[0] < misfit[1] < misfit[2]


def test_gradient_limit_and_monotonicity(ops):
    sp, tq = ops
    target = 5.0 + 3.0 * np.sin(sp / 600.0)
    lim = fill_map(sp, tq, target, X_BP, Y_BP, bounds=(0, 10), gradient_limit=(0.001, None))
    dx = np.diff(lim.values, axis=1) / np.diff(X_BP)
    assert np.abs(dx).max() <= 0.001 + 1e-7
    mono = fill_map(sp, tq, target, X_BP, Y_BP, bounds=(0, 10), monotonic={"x": 1})
    assert np.all(np.diff(mono.values, axis=1) >= -1e-7)
    free = fill_map(sp, tq, target, X_BP, Y_BP, bounds=(0, 10))
    assert np.any(np.diff(free.values, axis=1) < -1e-3)


def test_bad_shape_settings_refused(ops):
    sp, tq = ops
    with pytest.raises(ConfigError, match="must be > 0"):
        fill_map(sp, tq, plane(sp, tq), X_BP, Y_BP, bounds=(0, 10), gradient_limit=(-1.0, None))
    with pytest.raises(ConfigError, match=r"\+1 or -1"):
        fill_map(sp, tq, plane(sp, tq), X_BP, Y_BP, bounds=(0, 10), monotonic={"x": 2})


def test_bad_breakpoints_refused(ops):
    sp, tq = ops
    with pytest.raises(ConfigError, match="strictly increasing"):
        fill_map(sp, tq, plane(sp, tq), [1000, 1000, 2000], Y_BP, bounds=(0, 10))
    with pytest.raises(ConfigError, match="NaN"):
        fill_map(np.r_[sp[:-1], np.nan], tq, plane(sp, tq), X_BP, Y_BP, bounds=(0, 10))


def test_fill_maps_to_calibration_data(ops):
    sp, tq = ops
    frame = pd.DataFrame(
        {"speed_rpm": sp, "torque_nm": tq, "soi_deg": plane(sp, tq), "egr_pct": 40 - 0.005 * sp}
    )
    fills = fill_maps(
        frame, {"soi_deg": (-2, 10), "egr_pct": (0, 60)}, speed_bp=X_BP, torque_bp=Y_BP
    )
    cal = to_calibration(fills, provenance={"campaign": "test"})
    soi = cal["SOI_Main_KF"]
    assert soi.unit == "degCA" and soi.function == "InjCtl"
    np.testing.assert_allclose(soi.x.values, X_BP)
    np.testing.assert_allclose(soi.y.values, Y_BP)
    assert soi.value.shape == (4, 4)
    assert cal["EGR_Pos_KF"].unit == "%"
    assert cal.provenance["campaign"] == "test"


def test_fill_with_prior_keeps_the_prior_far_from_the_operating_points() -> None:
    """With a baseline prior the map meets the optimum at the points and keeps the baseline
    where no operating point informs it."""
    import numpy as np

    from calibrate.maps import fill_map

    x = np.array([1000.0, 1500.0, 2000.0, 2500.0, 3000.0, 3500.0, 4000.0])
    y = np.array([0.0, 50.0, 100.0, 150.0, 200.0, 250.0, 300.0])
    prior = 20.0 + 0.005 * x[None, :] + 0.02 * y[:, None]
    fill = fill_map(
        [2000.0, 2500.0],
        [100.0, 150.0],
        [40.0, 45.0],
        x,
        y,
        bounds=(0.0, 60.0),
        prior=prior,
        smoothing=1e-3,
    )
    assert abs(fill.residuals).max() < 1.0
    far = fill.values[-1, -1], prior[-1, -1]  # 4000 rpm, 300 Nm: far from both points
    assert abs(far[0] - far[1]) < 0.25 * abs(40.0 - (20.0 + 10.0 + 2.0))
    plain = fill_map([2000.0, 2500.0], [100.0, 150.0], [40.0, 45.0], x, y, bounds=(0.0, 60.0))
    assert abs(plain.values[-1, -1] - prior[-1, -1]) > abs(far[0] - far[1])
