"""Model quality: RMSE, R^2, leave-one-out (PRESS) RMSE, k-fold CV, validation error, outliers.

The outlier rule follows ETAS ASCMO: a training point is flagged when its leave-one-out
residual exceeds ``factor`` (default 3.5) times the model's leave-one-out RMSE. The scale is
the LOO RMSE rather than the training RMSE because an interpolating model (a GP on low-noise
data) has a near-zero training RMSE that would flag every point.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from sklearn.base import clone

from calibrate.jsonio import to_jsonable
from calibrate.models.base import Surrogate, as_matrix, as_vector
from plant.errors import ModelError

log = logging.getLogger(__name__)

OUTLIER_FACTOR = 3.5


def rmse(y: np.ndarray, pred: np.ndarray) -> float:
    """Root-mean-square error."""
    y, pred = np.asarray(y, dtype=float), np.asarray(pred, dtype=float)
    return float(np.sqrt(np.mean((y - pred) ** 2)))


def r2(y: np.ndarray, pred: np.ndarray) -> float:
    """Coefficient of determination (1 - SSE/SST; 1.0 for a perfect fit of constant data)."""
    y, pred = np.asarray(y, dtype=float), np.asarray(pred, dtype=float)
    sst = float(np.sum((y - y.mean()) ** 2))
    sse = float(np.sum((y - pred) ** 2))
    if sst == 0.0:
        return 1.0 if sse == 0.0 else 0.0
    return 1.0 - sse / sst


def kfold_predict(model: Surrogate, X: Any, y: Any, folds: int = 5, seed: int = 0) -> np.ndarray:
    """Out-of-fold predictions of a k-fold cross-validation (seeded shuffle).

    Each fold is predicted by a clone of ``model`` fitted on the other folds, with the same
    input scaling as the full model (``bounds`` taken from all the data).
    """
    A, _, labels = as_matrix(X)
    v = as_vector(y, A.shape[0], labels)
    n = A.shape[0]
    if folds < 2 or folds > n:
        raise ModelError(f"k-fold CV needs 2 <= folds <= n ({n}), got {folds}")
    rng = np.random.default_rng(seed)
    parts = np.array_split(rng.permutation(n), folds)
    out = np.empty(n)
    bounds = model.bounds
    if bounds is None:
        lo, hi = A.min(axis=0), A.max(axis=0)
        bounds = np.c_[lo, np.where(hi > lo, hi, lo + 1.0)].tolist()
    for f in parts:
        keep = np.ones(n, dtype=bool)
        keep[f] = False
        m = clone(model).set_params(bounds=bounds).fit(A[keep], v[keep])
        out[f] = m.predict(A[f])
    return out


def find_outliers(
    residuals: np.ndarray, scale: float, factor: float = OUTLIER_FACTOR
) -> np.ndarray:
    """Indices where ``|residuals| > factor * scale``."""
    r = np.abs(np.asarray(residuals, dtype=float))
    if not scale > 0:
        return np.zeros(0, dtype=int)
    return np.flatnonzero(r > factor * scale)


@dataclass
class Quality:
    """Quality figures of one fitted model (response units).

    Attributes
    ----------
    n : int
        Training points.
    rmse, r2 : float
        On the training points.
    loo_rmse, loo_r2 : float
        Leave-one-out (PRESS) RMSE and the predicted R^2.
    cv_rmse : float or None
        k-fold CV RMSE when computed.
    validation_rmse : float or None
        On separate validation points when given.
    outliers : list
        Labels (point ids) of points whose LOO residual exceeds 3.5 x ``loo_rmse``.
    outlier_residuals : list of float
        Their LOO residuals.
    excluded : list
        Labels excluded before the final refit (``exclude_outliers``).
    """

    n: int
    rmse: float
    r2: float
    loo_rmse: float
    loo_r2: float
    cv_rmse: float | None = None
    validation_rmse: float | None = None
    outliers: list = field(default_factory=list)
    outlier_residuals: list = field(default_factory=list)
    excluded: list = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """JSON-able dict (NaN becomes None)."""
        return to_jsonable(asdict(self))


def assess(
    model: Surrogate,
    X: Any | None = None,
    y: Any | None = None,
    *,
    labels: Any | None = None,
    folds: int | None = None,
    seed: int = 0,
    X_val: Any | None = None,
    y_val: Any | None = None,
    outlier_factor: float = OUTLIER_FACTOR,
) -> Quality:
    """Compute the quality figures of a fitted ``model``.

    Parameters
    ----------
    model : Surrogate
        A fitted model (its training data are used for RMSE, R^2 and LOO).
    X, y : optional
        Training data, needed only for k-fold CV (``folds``).
    labels : array-like, optional
        Labels of the training points (point ids) for the outlier list.
    folds : int, optional
        Also compute the k-fold CV RMSE.
    X_val, y_val : optional
        Validation points.
    """
    model._check_fitted()
    yt = model.y_train_
    fit = model.predict(model.X_train_)
    loo = model.loo_predict()
    res = yt - loo
    q = Quality(
        n=int(yt.size),
        rmse=rmse(yt, fit),
        r2=r2(yt, fit),
        loo_rmse=rmse(yt, loo),
        loo_r2=r2(yt, loo),
    )
    lab = np.asarray(labels) if labels is not None else np.arange(yt.size)
    idx = find_outliers(res, q.loo_rmse, outlier_factor)
    q.outliers = to_jsonable(list(lab[idx]))
    q.outlier_residuals = [float(v) for v in res[idx]]
    if folds:
        Xa = model.X_train_ if X is None else X
        ya = yt if y is None else y
        q.cv_rmse = rmse(np.asarray(ya, dtype=float), kfold_predict(model, Xa, ya, folds, seed))
    if X_val is not None and y_val is not None:
        q.validation_rmse = rmse(np.asarray(y_val, dtype=float), model.predict(X_val))
    return q


def refit_without_outliers(
    model: Surrogate, X: Any, y: Any, *, labels: Any | None = None, factor: float = OUTLIER_FACTOR
) -> tuple[Surrogate, list]:
    """Refit a clone of fitted ``model`` without its flagged outliers.

    Returns the refitted model (or ``model`` itself when nothing is flagged) and the labels
    excluded.
    """
    A, _, lab0 = as_matrix(X)
    v = as_vector(y, A.shape[0], lab0)
    lab = np.asarray(labels) if labels is not None else lab0
    res = model.loo_residuals()
    idx = find_outliers(res, rmse(v, model.loo_predict()), factor)
    if idx.size == 0:
        return model, []
    keep = np.ones(A.shape[0], dtype=bool)
    keep[idx] = False
    bounds = (
        model.bounds if model.bounds is not None else np.c_[model.x_low_, model.x_high_].tolist()
    )
    new = clone(model).set_params(bounds=bounds).fit(A[keep], v[keep])
    log.info("excluded %d outlier(s) and refitted: %s", idx.size, list(lab[idx]))
    return new, to_jsonable(list(lab[idx]))
