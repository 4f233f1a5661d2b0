"""Boundary models (convex hull, feasibility classifier) and quality figures."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from calibrate.models import (
    ConvexHullBoundary,
    FeasibilityClassifier,
    OperatingPointHulls,
    PolynomialSurrogate,
    assess,
    kfold_predict,
    refit_without_outliers,
)
from plant.errors import ModelError


def test_hull_membership_and_linear_constraints():
    rng = np.random.default_rng(0)
    square = np.array([[0, 0], [10, 0], [0, 100], [10, 100]], dtype=float)
    X = np.vstack([square, rng.uniform([0, 0], [10, 100], size=(20, 2))])
    hull = ConvexHullBoundary().fit(pd.DataFrame(X, columns=["a", "b"]))
    test = pd.DataFrame({"a": [5, 11, -0.1, 9.99], "b": [50, 50, 10, 99.9]})
    np.testing.assert_array_equal(hull(test), [True, False, False, True])
    A, b = hull.linear_constraints()
    inside = (test.to_numpy() @ A.T <= b[None, :] + 1e-9).all(axis=1)
    np.testing.assert_array_equal(inside, hull.contains(test))
    m = hull.margin(test)
    assert m[0] > 0 and m[1] < 0


def test_hull_refuses_flat_or_too_few():
    with pytest.raises(ModelError, match="at least 3 points"):
        ConvexHullBoundary().fit(np.array([[0, 0], [1, 1.0]]))
    with pytest.raises(ModelError, match="degenerate"):
        ConvexHullBoundary().fit(np.array([[0, 0], [1, 1], [2, 2], [3, 3.0]]))


def test_operating_point_hulls_by_id_and_nearest():
    rows = []
    rng = np.random.default_rng(1)
    for op, (sp, tq, lo) in enumerate([(1000, 50, 0.0), (3000, 200, 5.0)]):
        for x in rng.uniform(lo, lo + 1, size=(10, 2)):
            rows.append({"op_id": op, "speed_rpm": sp, "torque_nm": tq, "f1": x[0], "f2": x[1]})
    frame = pd.DataFrame(rows)
    hulls = OperatingPointHulls(["f1", "f2"]).fit(frame)
    centre0 = frame[frame.op_id == 0][["f1", "f2"]].mean()
    q = pd.DataFrame({"op_id": [0, 1], "f1": [centre0.f1] * 2, "f2": [centre0.f2] * 2})
    np.testing.assert_array_equal(hulls(q), [True, False])
    q2 = pd.DataFrame(
        {
            "speed_rpm": [1100.0, 2900.0],
            "torque_nm": [60.0, 190.0],
            "f1": [centre0.f1] * 2,
            "f2": [centre0.f2] * 2,
        }
    )
    np.testing.assert_array_equal(hulls(q2), [True, False])


@pytest.mark.parametrize("method", ["gpc", "svc"])
def test_classifier_separates_known_region(method):
    rng = np.random.default_rng(2)
    X = rng.uniform(-1, 1, size=(200, 2))
    feasible = (X**2).sum(axis=1) < 0.5
    clf = FeasibilityClassifier(method=method, random_state=0).fit(
        pd.DataFrame(X, columns=["a", "b"]), feasible
    )
    Xt = rng.uniform(-1, 1, size=(500, 2))
    truth = (Xt**2).sum(axis=1) < 0.5
    pred = clf(pd.DataFrame(Xt, columns=["a", "b"]))
    assert pred.dtype == bool
    assert (pred == truth).mean() > 0.9
    p = clf.predict_proba(np.array([[0.0, 0.0], [0.95, 0.95]]))
    assert p[0] > 0.8 and p[1] < 0.2
    np.testing.assert_allclose(clf.constraint(Xt[:5]), clf.predict_proba(Xt[:5]) - 0.5)


def test_classifier_needs_both_classes():
    X = np.random.default_rng(3).uniform(size=(20, 2))
    with pytest.raises(ModelError, match="feasible and infeasible"):
        FeasibilityClassifier().fit(X, np.ones(20, dtype=bool))


def test_classifier_state_round_trip():
    rng = np.random.default_rng(4)
    X = rng.uniform(-1, 1, size=(60, 2))
    clf = FeasibilityClassifier().fit(X, X[:, 0] > 0)
    meta, arrays = clf.get_state()
    again = FeasibilityClassifier.from_state(meta, arrays)
    np.testing.assert_allclose(again.predict_proba(X), clf.predict_proba(X))


def test_outlier_flagged_and_excluded():
    rng = np.random.default_rng(5)
    X = rng.uniform(size=(40, 2))
    y = 1 + X[:, 0] + X[:, 1] ** 2 + 0.01 * rng.normal(size=40)
    y[7] += 2.0
    labels = np.arange(100, 140)
    m = PolynomialSurrogate(order=2).fit(X, y)
    q = assess(m, labels=labels, folds=5)
    assert q.outliers == [107]
    assert abs(q.outlier_residuals[0]) > 1.0
    assert q.cv_rmse is not None and q.cv_rmse > 0
    assert 0 < q.r2 <= 1 and q.loo_rmse >= q.rmse
    refit, excluded = refit_without_outliers(m, X, y, labels=labels)
    assert excluded == [107]
    q2 = assess(refit)
    assert q2.loo_rmse < 0.2 * q.loo_rmse
    assert q2.n == 39


def test_validation_and_kfold():
    rng = np.random.default_rng(6)
    X = rng.uniform(size=(30, 2))
    y = X[:, 0] * 2 - X[:, 1]
    m = PolynomialSurrogate(order=1).fit(X, y)
    Xv = rng.uniform(size=(10, 2))
    q = assess(m, X, y, X_val=Xv, y_val=Xv[:, 0] * 2 - Xv[:, 1], folds=3)
    assert q.validation_rmse < 1e-10
    assert q.cv_rmse < 1e-10
    oof = kfold_predict(m, X, y, folds=5)
    np.testing.assert_allclose(oof, y, atol=1e-10)
    with pytest.raises(ModelError, match="folds"):
        kfold_predict(m, X, y, folds=1)
    d = q.as_dict()
    assert d["n"] == 30 and d["outliers"] == []
