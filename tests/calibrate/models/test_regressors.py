"""Surrogate regressors: recovery of known functions, exact LOO, transforms, errors, files."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from sklearn.exceptions import NotFittedError

from calibrate.models import (
    GaussianProcessSurrogate,
    PolynomialSurrogate,
    RBFSurrogate,
    load_model,
    save_model,
    select_model,
)
from calibrate.models.gp import matern52
from calibrate.models.poly import design_matrix
from calibrate.models.transforms import OutputTransform
from plant.errors import ModelError


def smooth(X: np.ndarray) -> np.ndarray:
    return np.sin(3 * X[:, 0]) + X[:, 1] ** 2 + 0.5 * X[:, 2]


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    X = rng.uniform(size=(60, 3))
    Xt = rng.uniform(size=(400, 3))
    return X, smooth(X), Xt, smooth(Xt)


def rmse(a, b):
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


@pytest.mark.parametrize(
    "cls,tol",
    [
        (GaussianProcessSurrogate, 0.01),
        (RBFSurrogate, 0.06),
        (lambda: PolynomialSurrogate(order=3), 0.04),
    ],
)
def test_recovers_smooth_function(data, cls, tol):
    X, y, Xt, yt = data
    m = cls().fit(X, y)
    assert rmse(m.predict(Xt), yt) < tol
    assert rmse(m.predict(Xt), yt) < 0.1 * np.std(yt)


def test_gp_uncertainty_grows_away_from_data(data):
    X, y, _, _ = data
    m = GaussianProcessSurrogate().fit(X, y)
    _, s_near = m.predict(X[:5] + 1e-4, return_std=True)
    _, s_far = m.predict(np.full((1, 3), 3.0), return_std=True)
    assert np.all(s_near >= 0)
    assert s_far[0] > 10 * s_near.max()


def test_gp_loo_equals_brute_force_refit(data):
    X, y, _, _ = data
    X, y = X[:25], y[:25] + 0.01 * np.random.default_rng(1).normal(size=25)
    m = GaussianProcessSurrogate().fit(X, y)
    loo = m.loo_predict()
    Xs = m._scale(X)
    zn = (y - m.y_mean_) / m.y_std_
    for i in range(len(y)):
        keep = np.arange(len(y)) != i
        K = matern52(Xs[keep], Xs[keep], m.length_scale_, m.constant_)
        K += (m.noise_ + 1e-10) * np.eye(keep.sum())
        ks = matern52(Xs[i : i + 1], Xs[keep], m.length_scale_, m.constant_)
        brute = m.y_mean_ + m.y_std_ * (ks @ np.linalg.solve(K, zn[keep]))[0]
        assert loo[i] == pytest.approx(brute, abs=1e-8)


def test_poly_loo_equals_brute_force_refit(data):
    X, y, _, _ = data
    m = PolynomialSurrogate(order=2).fit(X[:30], y[:30])
    loo = m.loo_predict()
    U = 2 * m._scale(X[:30]) - 1
    for i in range(30):
        keep = np.arange(30) != i
        M = design_matrix(U[keep], m.exponents_)
        b = np.linalg.lstsq(M, y[:30][keep], rcond=None)[0]
        assert loo[i] == pytest.approx(
            (design_matrix(U[i : i + 1], m.exponents_) @ b)[0], abs=1e-10
        )


def test_rbf_loo_equals_brute_force_refit(data):
    X, y, _, _ = data
    noisy = y[:40] + 0.02 * np.random.default_rng(2).normal(size=40)
    m = RBFSurrogate().fit(X[:40], noisy)
    loo = m.loo_predict()
    bounds = np.c_[m.x_low_, m.x_high_]
    for i in range(0, 40, 4):
        keep = np.arange(40) != i
        r = RBFSurrogate(smoothing=m.smoothing_, bounds=bounds).fit(X[:40][keep], noisy[keep])
        assert loo[i] == pytest.approx(r.predict(X[i : i + 1])[0], abs=1e-7)


def test_rbf_smoothing_increases_with_noise(data):
    X, y, _, _ = data
    clean = RBFSurrogate().fit(X, y)
    noisy = RBFSurrogate().fit(X, y + 0.3 * np.random.default_rng(3).normal(size=len(y)))
    assert noisy.smoothing_ > clean.smoothing_


def test_stepwise_press_drops_irrelevant_terms():
    rng = np.random.default_rng(4)
    X = rng.uniform(-1, 1, size=(50, 3))
    y = 1 + 2 * X[:, 0] + 3 * X[:, 1] ** 2 + 0.01 * rng.normal(size=50)
    full = PolynomialSurrogate(order=2, stepwise="none").fit(X, y)
    step = PolynomialSurrogate(order=2, stepwise="press").fit(X, y)
    assert len(step.terms()) < len(full.terms())
    kept = step.terms(["a", "b", "c"])
    assert "a" in kept and "b^2" in kept
    assert step.press_ <= full.press_ * 1.0001
    assert full.terms()[0] == "1" and len(full.terms()) == 10


def test_poly_exact_on_quadratic():
    rng = np.random.default_rng(5)
    X = rng.uniform(size=(20, 2))
    y = 1 + X[:, 0] - 2 * X[:, 0] * X[:, 1] + 0.5 * X[:, 1] ** 2
    m = PolynomialSurrogate(order=2, stepwise="none").fit(X, y)
    Xt = rng.uniform(size=(10, 2))
    yt = 1 + Xt[:, 0] - 2 * Xt[:, 0] * Xt[:, 1] + 0.5 * Xt[:, 1] ** 2
    np.testing.assert_allclose(m.predict(Xt), yt, atol=1e-10)
    np.testing.assert_allclose(m.loo_predict(), y, atol=1e-9)


@pytest.mark.parametrize("kind", ["log", "boxcox"])
def test_transform_round_trip(kind):
    y = np.exp(np.linspace(-2, 3, 50))
    t = OutputTransform(kind).fit(y)
    np.testing.assert_allclose(t.inverse(t.transform(y)), y, rtol=1e-10)
    z = t.transform(y)
    h = 1e-6
    np.testing.assert_allclose(
        t.inverse_derivative(z), (t.inverse(z + h) - t.inverse(z)) / h, rtol=1e-4
    )


def test_log_transform_helps_exponential_response():
    rng = np.random.default_rng(6)
    X = rng.uniform(size=(40, 2))
    y = np.exp(4 * X[:, 0] + 2 * X[:, 1])
    Xt = rng.uniform(size=(300, 2))
    yt = np.exp(4 * Xt[:, 0] + 2 * Xt[:, 1])
    plain = PolynomialSurrogate(order=1).fit(X, y)
    logged = PolynomialSurrogate(order=1, transform="log").fit(X, y)
    assert rmse(logged.predict(Xt), yt) < 1e-8 * yt.max()
    assert rmse(plain.predict(Xt), yt) > 100 * rmse(logged.predict(Xt), yt)
    _, sd = logged.predict(Xt, return_std=True)
    assert np.all(np.isfinite(sd))


def test_log_transform_refuses_non_positive():
    X = np.random.default_rng(7).uniform(size=(20, 2))
    y = X[:, 0] - 0.5
    with pytest.raises(ModelError, match="positive"):
        GaussianProcessSurrogate(transform="log").fit(X, y)


@pytest.mark.parametrize("cls", [GaussianProcessSurrogate, PolynomialSurrogate, RBFSurrogate])
def test_predict_before_fit_refused(cls):
    m = cls()
    with pytest.raises(NotFittedError):
        m.predict(np.zeros((1, 2)))
    with pytest.raises(ModelError, match="not fitted"):
        m.predict(np.zeros((1, 2)))


def test_too_few_points_says_how_many():
    X = np.random.default_rng(8).uniform(size=(8, 4))
    with pytest.raises(ModelError, match=r"needs at least 16 points, got 8"):
        PolynomialSurrogate(order=2).fit(X, X[:, 0])
    with pytest.raises(ModelError, match=r"needs at least"):
        select_model(X[:4], X[:4, 0], kinds=("poly",))


def test_nan_refused_with_point_ids():
    X = pd.DataFrame(
        {"a": [0.1, 0.2, np.nan, 0.4, 0.5, 0.6], "b": [1, 2, 3, 4, 5, 6.0]},
        index=[11, 12, 13, 14, 15, 16],
    )
    with pytest.raises(ModelError, match="13"):
        GaussianProcessSurrogate().fit(X, np.arange(6.0))
    with pytest.raises(ModelError, match=r"y has NaN.*15"):
        GaussianProcessSurrogate().fit(
            X.fillna(0.3), pd.Series([1, 2, 3, 4, np.nan, 6.0], index=X.index)
        )


def test_dataframe_columns_remembered(data):
    X, y, _, _ = data
    df = pd.DataFrame(X, columns=["a", "b", "c"])
    m = PolynomialSurrogate().fit(df, y)
    np.testing.assert_allclose(m.predict(df[["c", "b", "a"]]), m.predict(X))
    with pytest.raises(ModelError, match="lacks column"):
        m.predict(df[["a", "b"]])


def test_gp_hyperparameters_on_subset_for_large_data():
    rng = np.random.default_rng(9)
    X = rng.uniform(size=(400, 2))
    y = np.sin(4 * X[:, 0]) * np.cos(3 * X[:, 1])
    m = GaussianProcessSurrogate(max_hyper_points=120, n_restarts=0).fit(X, y)
    assert m.n_hyper_points_ == 120
    assert m.alpha_.shape == (400,)
    Xt = rng.uniform(size=(200, 2))
    assert rmse(m.predict(Xt), np.sin(4 * Xt[:, 0]) * np.cos(3 * Xt[:, 1])) < 1e-3


@pytest.mark.parametrize(
    "make",
    [
        lambda: GaussianProcessSurrogate(transform="log"),
        lambda: PolynomialSurrogate(order=3, transform="boxcox"),
        lambda: RBFSurrogate(),
    ],
)
def test_save_load_identical_predictions(tmp_path, data, make):
    X, y, Xt, _ = data
    df = pd.DataFrame(X, columns=["a", "b", "c"])
    m = make().fit(df, y + 3.0)
    jpath, npath = save_model(m, tmp_path / "model")
    assert jpath.is_file() and npath.is_file()
    with np.load(npath, allow_pickle=False) as z:
        assert "X_train" in z.files
    r = load_model(tmp_path / "model.json")
    p1, s1 = m.predict(Xt, return_std=True)
    p2, s2 = r.predict(Xt, return_std=True)
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(m.loo_predict(), r.loo_predict())
    assert list(r.feature_names_in_) == ["a", "b", "c"]


def test_load_refuses_damaged_file(tmp_path, data):
    from plant.errors import FormatError

    X, y, _, _ = data
    save_model(PolynomialSurrogate().fit(X, y), tmp_path / "m")
    (tmp_path / "m.json").write_text('{"format": "something-else"}')
    with pytest.raises(FormatError, match="not a model file"):
        load_model(tmp_path / "m")
    with pytest.raises(FormatError, match="missing"):
        load_model(tmp_path / "nothing")


def test_select_model_prefers_exact_family():
    rng = np.random.default_rng(10)
    X = rng.uniform(size=(40, 2))
    y = 1 + X[:, 0] + 2 * X[:, 1] ** 2 - X[:, 0] * X[:, 1]
    best, scores = select_model(X, y)
    assert best.kind == "poly"
    assert set(scores) == {"gp", "poly", "rbf"}
    assert scores["poly"] < 1e-8


def test_gp_coarse_to_fine_hyperparameters():
    rng = np.random.default_rng(11)
    X = rng.uniform(size=(700, 2))
    y = np.sin(4 * X[:, 0]) * np.cos(3 * X[:, 1]) + 0.01 * rng.normal(size=700)
    m = GaussianProcessSurrogate(max_hyper_points=600, n_restarts=1).fit(X, y)
    assert m.n_hyper_points_ == 600
    assert 1e-5 < m.noise_ * m.y_std_**2 < 1e-3  # the noise variance (0.01^2) is recovered
    Xt = rng.uniform(size=(300, 2))
    assert rmse(m.predict(Xt), np.sin(4 * Xt[:, 0]) * np.cos(3 * Xt[:, 1])) < 0.01
