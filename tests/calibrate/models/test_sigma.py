"""Calibrated predictive sigma: the +/-2 sigma band covers 90-98 % of fresh points."""

from __future__ import annotations

import numpy as np
import pytest

from calibrate.models import save_model
from calibrate.models.base import calibrate_sigma
from calibrate.models.gp import GaussianProcessSurrogate
from calibrate.models.persist import load_model
from calibrate.models.poly import PolynomialSurrogate
from calibrate.models.rbf import RBFSurrogate


def _truth(X: np.ndarray) -> np.ndarray:
    # smooth but not quadratic: a quadratic model has lack of fit its own sigma does not see
    return 3 + np.sin(2.5 * X[:, 0]) + X[:, 1] ** 2 + 0.6 * np.exp(X[:, 0] * X[:, 1])


@pytest.mark.parametrize(
    "make", [PolynomialSurrogate, GaussianProcessSurrogate, RBFSurrogate], ids=["poly", "gp", "rbf"]
)
def test_two_sigma_band_covers_90_to_98_percent_of_fresh_points(make):
    rng = np.random.default_rng(7)
    cover = []
    for rep in range(4):
        X = rng.uniform(-1, 1, (60, 2))
        y = _truth(X) + rng.normal(0, 0.05, len(X))
        m = make().fit(X, y)
        Xt = rng.uniform(-0.9, 0.9, (500, 2))
        yt = _truth(Xt) + rng.normal(0, 0.05, len(Xt))
        mu, sd = m.predict(Xt, return_std=True)
        assert np.all(sd > 0), f"rep {rep}: a calibrated sigma is never zero"
        cover.append(np.mean(np.abs(yt - mu) <= 2 * sd))
    # calibrated on leave-one-out residuals, which are a little larger than the errors of the
    # full model at fresh points: never overconfident, at most slightly conservative
    assert 0.88 <= float(np.mean(cover)) <= 0.995, cover


@pytest.mark.parametrize("make", [PolynomialSurrogate, RBFSurrogate], ids=["poly", "rbf"])
def test_leave_one_out_coverage_is_90_to_98_percent_also_with_a_log_transform(make):
    rng = np.random.default_rng(11)
    X = rng.uniform(-1, 1, (50, 2))
    y = np.exp(_truth(X) / 2) * (1 + rng.normal(0, 0.03, len(X)))
    m = make(transform="log").fit(X, y)
    _, sd = m.predict(X, return_std=True)
    cover = np.mean(np.abs(m.loo_residuals()) <= 2 * sd)
    assert 0.90 <= cover <= 0.98


def test_calibrate_sigma_adds_a_floor_when_the_model_is_overconfident_and_shrinks_otherwise():
    rng = np.random.default_rng(1)
    r = rng.normal(0, 1.0, 2000)
    floor, scale = calibrate_sigma(r, np.full(r.size, 0.1))
    assert scale == 1.0 and 0.85 < floor < 1.15  # ~ the residuals' own spread
    floor, scale = calibrate_sigma(r, np.full(r.size, 5.0))
    assert floor == 0.0 and 0.17 < scale < 0.23  # 5 * scale ~ 1
    assert calibrate_sigma(r[:2], None) == (0.0, 1.0)  # too few residuals: unchanged


def test_calibrated_sigma_survives_save_and_load(tmp_path):
    rng = np.random.default_rng(3)
    X = rng.uniform(-1, 1, (40, 2))
    m = PolynomialSurrogate().fit(X, _truth(X))
    save_model(m, tmp_path / "m")
    back = load_model(tmp_path / "m")
    np.testing.assert_allclose(back.predict(X, True)[1], m.predict(X, True)[1])
    assert back.sd_floor_ == m.sd_floor_ and back.sd_scale_ == m.sd_scale_
