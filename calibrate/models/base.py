"""The common base of the surrogate regressors.

Every surrogate is a scikit-learn estimator: settings in ``__init__``, work in :meth:`fit`
(returns ``self``), learned attributes ending in ``_``, and :meth:`predict` refusing before
fit. The base class does the shared work once:

- validation of ``X`` and ``y`` (NaN / infinite values are refused with their row numbers or
  the ``point_id`` index of a DataFrame; too few points for the model is refused with the
  number needed);
- scaling of the inputs to [0, 1] (from ``bounds`` if given, else from the data range);
- the output transform (:class:`~calibrate.models.transforms.OutputTransform`);
- leave-one-out predictions in the response's units from each model's closed form.

A subclass implements ``_fit(Xs, z)``, ``_predict(Xs, return_std)``, ``_loo(self) ->
z_loo``, ``_min_points(d)`` and ``_get_state()`` / ``_set_state()`` for persistence.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.exceptions import NotFittedError

from calibrate.models.transforms import OutputTransform
from plant.errors import ModelError

log = logging.getLogger(__name__)


class NotFittedModelError(ModelError, NotFittedError):
    """A model was used before :meth:`fit` (both a ModelError and sklearn's NotFittedError)."""


def as_matrix(X: Any, name: str = "X") -> tuple[np.ndarray, list[str] | None, np.ndarray]:
    """Convert ``X`` to a float matrix; return it, its column names and row labels.

    Raises
    ------
    ModelError
        If ``X`` is not two-dimensional or holds NaN / infinite values (naming the rows).
    """
    cols: list[str] | None = None
    if isinstance(X, pd.DataFrame):
        cols = [str(c) for c in X.columns]
        labels = X.index.to_numpy()
        A = X.to_numpy(dtype=float)
    else:
        A = np.asarray(X, dtype=float)
        if A.ndim == 1:
            A = A.reshape(-1, 1)
        labels = np.arange(A.shape[0])
    if A.ndim != 2:
        raise ModelError(f"{name} must be two-dimensional, got shape {A.shape}")
    bad = ~np.isfinite(A).all(axis=1)
    if bad.any():
        rows = ", ".join(str(v) for v in labels[bad][:10])
        raise ModelError(f"{name} has NaN or infinite values in {int(bad.sum())} row(s): {rows}")
    return A, cols, labels


def as_vector(y: Any, n: int, labels: np.ndarray) -> np.ndarray:
    """Convert ``y`` to a float vector of length ``n``, refusing NaN (naming the rows)."""
    v = np.asarray(y, dtype=float).reshape(-1)
    if v.shape[0] != n:
        raise ModelError(f"y has {v.shape[0]} values but X has {n} rows")
    bad = ~np.isfinite(v)
    if bad.any():
        rows = ", ".join(str(x) for x in labels[bad][:10])
        raise ModelError(f"y has NaN or infinite values in {int(bad.sum())} row(s): {rows}")
    return v


#: the +/-2 sigma band of a calibrated model covers this share of its leave-one-out residuals
SIGMA_COVERAGE = 0.95


def _coverage(r: np.ndarray, sd: np.ndarray) -> float:
    return float(np.mean(np.abs(r) <= 2.0 * sd))


def calibrate_sigma(
    residuals: np.ndarray, sd: np.ndarray | None, coverage: float = SIGMA_COVERAGE
) -> tuple[float, float]:
    """``(floor, scale)`` so that ``scale * sqrt(sd**2 + floor**2)`` is an honest sigma.

    The model's own uncertainty ``sd`` at the training points (zeros for models without one)
    is judged on the leave-one-out ``residuals`` (transformed units): if the +/-2 sigma band
    covers less than ``coverage`` of them, a floor (the part of the error the model does not
    see: noise, lack of fit) is added, the smallest that reaches ``coverage``; if it covers
    more, the band is scaled down (never below what reaches ``coverage``). With
    ``coverage = 0.95`` the calibrated band covers 90-98 % of the points for any n >= 20.
    """
    r = np.asarray(residuals, dtype=float)
    ok = np.isfinite(r)
    r = r[ok]
    if r.size < 3:
        return 0.0, 1.0
    s = np.zeros_like(r) if sd is None else np.asarray(sd, dtype=float)[ok]
    s = np.where(np.isfinite(s), np.abs(s), 0.0)
    if _coverage(r, s) < coverage:
        lo, hi = 0.0, float(np.max(np.abs(r))) / 2.0 + 1e-300
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if _coverage(r, np.sqrt(s**2 + mid**2)) >= coverage:
                hi = mid
            else:
                lo = mid
        return hi, 1.0
    lo, hi = 0.0, 1.0
    if not np.any(s > 0):
        return 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if _coverage(r, mid * s) >= coverage:
            hi = mid
        else:
            lo = mid
    return 0.0, hi


class Surrogate(RegressorMixin, BaseEstimator):
    """Base class of the surrogate regressors (do not use directly).

    Parameters
    ----------
    transform : {"none", "log", "boxcox"}
        Output transform.
    bounds : sequence of (low, high), optional
        Input ranges used to scale the inputs to [0, 1]; default: the data range.
    """

    #: short name used in reports and files
    kind: str = "base"

    def __init__(
        self, transform: str = "none", bounds: Sequence[Sequence[float]] | None = None
    ) -> None:
        self.transform = transform
        self.bounds = bounds

    # --- subclass hooks -------------------------------------------------------------------
    def _min_points(self, d: int) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def _fit(self, Xs: np.ndarray, z: np.ndarray) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _predict(
        self, Xs: np.ndarray, return_std: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _loo(self) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _get_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:  # pragma: no cover
        raise NotImplementedError

    def _set_state(
        self, meta: dict[str, Any], arrays: dict[str, np.ndarray]
    ) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def has_std(self) -> bool:
        """Whether ``predict(X, return_std=True)`` gives a model uncertainty (for a model
        without its own, the calibrated leave-one-out sigma)."""
        return float(getattr(self, "sd_floor_", 0.0)) > 0

    # --- public API -----------------------------------------------------------------------
    def min_points(self, n_features: int) -> int:
        """The number of training points this model needs for ``n_features`` inputs."""
        return self._min_points(n_features)

    def fit(self, X: Any, y: Any) -> Surrogate:
        """Fit the model to inputs ``X`` (n, d) and targets ``y`` (n,).

        Returns
        -------
        self

        Raises
        ------
        ModelError
            NaN / infinite data (naming the rows), too few points (saying how many are needed),
            a transform that does not apply to the targets.
        """
        A, cols, labels = as_matrix(X)
        v = as_vector(y, A.shape[0], labels)
        n, d = A.shape
        need = self._min_points(d)
        if n < need:
            raise ModelError(
                f"{type(self).__name__} with {d} input(s) needs at least {need} points, got {n}"
            )
        lo, hi = self._input_range(A)
        self.x_low_ = lo
        self.x_high_ = hi
        self.n_features_in_ = d
        if cols is not None:
            self.feature_names_in_ = np.asarray(cols, dtype=object)
        self.transform_ = OutputTransform(self.transform).fit(v)
        z = self.transform_.transform(v)
        self.X_train_ = A.copy()
        self.y_train_ = v.copy()
        self._fit(self._scale(A), z)
        self.sd_floor_, self.sd_scale_ = calibrate_sigma(
            z - self._loo(), self._predict(self._scale(A), True)[1]
        )
        return self

    def predict(
        self, X: Any, return_std: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Predict the response at ``X``; with ``return_std`` also its standard deviation.

        Models without an uncertainty return zeros as the standard deviation.
        """
        self._check_fitted()
        A = self._matrix_for_predict(X)
        z, sz = self._predict(self._scale(A), return_std)
        y = self.transform_.inverse(z)
        if not return_std:
            return y
        if sz is None:
            sz = np.zeros_like(z)
        floor = float(getattr(self, "sd_floor_", 0.0))
        scale = float(getattr(self, "sd_scale_", 1.0))
        sz = scale * np.sqrt(sz**2 + floor**2)
        return y, self.transform_.inverse_std(z, sz)

    def loo_predict(self) -> np.ndarray:
        """Leave-one-out predictions at the training points, in the response's units.

        Closed form for every model (hyperparameters held at their fitted values).
        """
        self._check_fitted()
        return self.transform_.inverse(self._loo())

    def loo_residuals(self) -> np.ndarray:
        """``y - loo_predict()``."""
        return self.y_train_ - self.loo_predict()

    # --- helpers --------------------------------------------------------------------------
    def _input_range(self, A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = A.shape[1]
        if self.bounds is not None:
            b = np.asarray(self.bounds, dtype=float)
            if b.shape != (d, 2):
                raise ModelError(f"bounds must have shape ({d}, 2), got {b.shape}")
            lo, hi = b[:, 0].copy(), b[:, 1].copy()
        else:
            lo, hi = A.min(axis=0), A.max(axis=0)
        span = hi - lo
        const = ~(span > 0)
        if const.any():
            # a constant input carries no information; keep it harmless
            hi = np.where(const, lo + 1.0, hi)
        return lo, hi

    def _scale(self, A: np.ndarray) -> np.ndarray:
        return (A - self.x_low_) / (self.x_high_ - self.x_low_)

    def _matrix_for_predict(self, X: Any) -> np.ndarray:
        if isinstance(X, pd.DataFrame) and hasattr(self, "feature_names_in_"):
            missing = [c for c in self.feature_names_in_ if c not in X.columns]
            if missing:
                raise ModelError(f"prediction input lacks column(s): {', '.join(missing)}")
            X = X[list(self.feature_names_in_)]
        A, _, _ = as_matrix(X)
        if A.shape[1] != self.n_features_in_:
            raise ModelError(
                f"X has {A.shape[1]} feature(s), the model was fitted with {self.n_features_in_}"
            )
        return A

    def _check_fitted(self) -> None:
        if not hasattr(self, "transform_"):
            raise NotFittedModelError(
                f"this {type(self).__name__} is not fitted yet; call fit(X, y) first"
            )

    def __sklearn_is_fitted__(self) -> bool:
        return hasattr(self, "transform_")
