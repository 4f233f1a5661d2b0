"""Boundary and feasibility models: where the surrogates may be trusted and used.

- :class:`ConvexHullBoundary`: the convex hull of the measured points in scaled coordinates
  (scipy Delaunay for membership, the hull's facet equations as linear inequalities for the
  optimiser). :class:`OperatingPointHulls` keeps one per operating point.
- :class:`FeasibilityClassifier`: a probabilistic classifier (GaussianProcessClassifier or
  SVC with Platt probabilities) trained on feasible vs infeasible / unstable / limit-hit
  points; feasible where ``P(feasible) >= threshold``.

Every boundary is callable as ``boundary(frame) -> bool array`` so it can be passed as the
``feasibility`` callable of the plans package's augmentation; ``constraint(X)`` gives a
value that is >= 0 inside, for optimisation.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd
from scipy.spatial import ConvexHull, Delaunay, QhullError
from sklearn.calibration import CalibratedClassifierCV
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessClassifier
from sklearn.gaussian_process.kernels import RBF, ConstantKernel
from sklearn.svm import SVC

from calibrate.models.base import NotFittedModelError, as_matrix
from plant.errors import ModelError

log = logging.getLogger(__name__)


def _frame_matrix(X: Any, features: Sequence[str] | None) -> np.ndarray:
    if isinstance(X, pd.DataFrame) and features is not None:
        missing = [f for f in features if f not in X.columns]
        if missing:
            raise ModelError(f"boundary input lacks column(s): {', '.join(missing)}")
        X = X[list(features)]
    return as_matrix(X)[0]


def _range(
    A: np.ndarray, bounds: Sequence[Sequence[float]] | None
) -> tuple[np.ndarray, np.ndarray]:
    if bounds is not None:
        b = np.asarray(bounds, dtype=float)
        if b.shape != (A.shape[1], 2):
            raise ModelError(f"bounds must have shape ({A.shape[1]}, 2), got {b.shape}")
        lo, hi = b[:, 0], b[:, 1]
    else:
        lo, hi = A.min(axis=0), A.max(axis=0)
    return lo, np.where(hi > lo, hi, lo + 1.0)


class ConvexHullBoundary:
    """Convex-hull validity region of a point cloud.

    Parameters
    ----------
    bounds : sequence of (low, high), optional
        Scaling ranges (default: the data range), so the tolerance is in scaled units.
    tolerance : float, default 1e-9
        Points this far outside (scaled units) still count as inside.

    Attributes
    ----------
    equations_ : ndarray (m, d + 1)
        Facet equations ``normal . xs + offset <= 0`` inside (scaled coordinates).
    features_ : list of str or None
        Column names when fitted on a DataFrame.
    """

    def __init__(
        self, bounds: Sequence[Sequence[float]] | None = None, tolerance: float = 1e-9
    ) -> None:
        self.bounds = bounds
        self.tolerance = tolerance

    def fit(self, X: Any, y: Any = None) -> ConvexHullBoundary:
        """Build the hull of the rows of ``X`` (``y`` ignored)."""
        A, cols, _ = as_matrix(X)
        n, d = A.shape
        if n < d + 1:
            raise ModelError(
                f"a convex hull in {d} dimensions needs at least {d + 1} points, got {n}"
            )
        self.low_, self.high_ = _range(A, self.bounds)
        S = (A - self.low_) / (self.high_ - self.low_)
        try:
            self.delaunay_ = Delaunay(S) if d > 1 else None
            hull = ConvexHull(S) if d > 1 else None
        except QhullError as exc:
            raise ModelError(
                "the points span a degenerate (flat) region; no convex hull: "
                f"{str(exc).splitlines()[0]}"
            ) from None
        if d == 1:
            self.equations_ = np.array([[1.0, -S.max()], [-1.0, S.min()]])
        else:
            self.equations_ = hull.equations
        self.points_ = A.copy()
        self.features_ = cols
        return self

    def _check(self) -> None:
        if not hasattr(self, "equations_"):
            raise NotFittedModelError("this ConvexHullBoundary is not fitted yet")

    def _scaled(self, X: Any) -> np.ndarray:
        self._check()
        return (_frame_matrix(X, self.features_) - self.low_) / (self.high_ - self.low_)

    def margin(self, X: Any) -> np.ndarray:
        """Signed distance-like margin (scaled units): >= 0 inside, < 0 outside."""
        S = self._scaled(X)
        return -(S @ self.equations_[:, :-1].T + self.equations_[:, -1]).max(axis=1)

    def contains(self, X: Any) -> np.ndarray:
        """Boolean array: which rows of ``X`` lie in the hull (Delaunay simplex search)."""
        S = self._scaled(X)
        if self.delaunay_ is None:
            return self.margin(X) >= -self.tolerance
        inside = self.delaunay_.find_simplex(S, tol=self.tolerance) >= 0
        return inside | (self.margin(X) >= -self.tolerance)

    def linear_constraints(self) -> tuple[np.ndarray, np.ndarray]:
        """``(A, b)`` with ``A @ x <= b`` inside, ``x`` in physical units."""
        self._check()
        span = self.high_ - self.low_
        N = self.equations_[:, :-1] / span
        b = -self.equations_[:, -1] + N @ self.low_
        return N, b

    def constraint(self, X: Any) -> np.ndarray:
        """Optimisation constraint value (>= 0 inside): :meth:`margin`."""
        return self.margin(X)

    def __call__(self, X: Any) -> np.ndarray:
        return self.contains(X)

    def get_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """JSON-able settings and arrays (the hull is rebuilt from the points)."""
        self._check()
        return (
            {
                "class": "hull",
                "bounds": np.c_[self.low_, self.high_].tolist(),
                "tolerance": self.tolerance,
                "features": self.features_,
            },
            {"points": self.points_},
        )

    @classmethod
    def from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> ConvexHullBoundary:
        """Rebuild from :meth:`get_state`."""
        X = arrays["points"]
        if meta.get("features"):
            X = pd.DataFrame(X, columns=meta["features"])
        return cls(bounds=meta["bounds"], tolerance=meta["tolerance"]).fit(X)


class OperatingPointHulls:
    """One :class:`ConvexHullBoundary` per operating point, over the factors.

    Parameters
    ----------
    factors : sequence of str
        Factor columns.
    bounds : sequence of (low, high), optional
        Factor ranges used for scaling (default: per operating point, the data range).
    tolerance : float
        See :class:`ConvexHullBoundary`.
    """

    def __init__(
        self,
        factors: Sequence[str],
        bounds: Sequence[Sequence[float]] | None = None,
        tolerance: float = 1e-9,
    ) -> None:
        self.factors = list(factors)
        self.bounds = bounds
        self.tolerance = tolerance

    def fit(self, frame: pd.DataFrame, y: Any = None) -> OperatingPointHulls:
        """Build the hulls from a frame with ``op_id``, ``speed_rpm``, ``torque_nm`` and factors."""
        need = ["op_id", "speed_rpm", "torque_nm", *self.factors]
        missing = [c for c in need if c not in frame.columns]
        if missing:
            raise ModelError(f"hull data lacks column(s): {', '.join(missing)}")
        self.hulls_: dict[Any, ConvexHullBoundary] = {}
        ops = []
        for op, grp in frame.groupby("op_id", sort=True):
            self.hulls_[op] = ConvexHullBoundary(self.bounds, self.tolerance).fit(grp[self.factors])
            ops.append((op, float(grp["speed_rpm"].mean()), float(grp["torque_nm"].mean())))
        self.op_ids_ = [o[0] for o in ops]
        self.op_xy_ = np.array([[o[1], o[2]] for o in ops], dtype=float)
        return self

    def op_of(self, frame: pd.DataFrame) -> np.ndarray:
        """Operating point of each row: its ``op_id`` or the nearest (scaled speed/torque)."""
        if not hasattr(self, "hulls_"):
            raise NotFittedModelError("these OperatingPointHulls are not fitted yet")
        if "op_id" in frame.columns:
            ids = frame["op_id"].to_numpy()
            unknown = sorted({str(v) for v in ids if v not in self.hulls_})
            if unknown:
                raise ModelError(f"no hull for operating point(s) {', '.join(unknown)}")
            return ids
        xy = frame[["speed_rpm", "torque_nm"]].to_numpy(dtype=float)
        span = np.ptp(self.op_xy_, axis=0)
        span = np.where(span > 0, span, 1.0)
        dist = (((xy[:, None, :] - self.op_xy_[None]) / span) ** 2).sum(axis=2)
        return np.asarray(self.op_ids_, dtype=object)[dist.argmin(axis=1)]

    def __call__(self, frame: pd.DataFrame) -> np.ndarray:
        ops = self.op_of(frame)
        out = np.zeros(len(frame), dtype=bool)
        for op in set(ops.tolist()):
            rows = np.flatnonzero(ops == op)
            out[rows] = self.hulls_[op].contains(frame.iloc[rows][self.factors])
        return out

    contains = __call__


class FeasibilityClassifier:
    """Probabilistic feasibility model trained on feasible / infeasible points.

    Parameters
    ----------
    method : {"gpc", "svc"}, default "gpc"
        GaussianProcessClassifier (ARD RBF kernel) or SVC (RBF kernel, Platt probabilities
        by cross-validated sigmoid calibration).
    threshold : float, default 0.5
        Feasible where ``P(feasible) >= threshold``.
    C : float, default 10.0
        SVC regularisation.
    random_state : int, default 0
        Seed (GPC restarts, SVC's Platt calibration).
    bounds : sequence of (low, high), optional
        Input scaling ranges (default: the data range).
    """

    def __init__(
        self,
        method: str = "gpc",
        threshold: float = 0.5,
        C: float = 10.0,
        random_state: int = 0,
        bounds: Sequence[Sequence[float]] | None = None,
    ) -> None:
        self.method = method
        self.threshold = threshold
        self.C = C
        self.random_state = random_state
        self.bounds = bounds

    def fit(self, X: Any, feasible: Any) -> FeasibilityClassifier:
        """Fit on inputs ``X`` and boolean labels ``feasible``."""
        A, cols, _ = as_matrix(X)
        yb = np.asarray(feasible).astype(bool).reshape(-1)
        if yb.size != A.shape[0]:
            raise ModelError(f"feasible has {yb.size} labels but X has {A.shape[0]} rows")
        n_ok, n_bad = int(yb.sum()), int((~yb).sum())
        if n_ok == 0 or n_bad == 0:
            raise ModelError(
                f"a feasibility classifier needs feasible and infeasible points; "
                f"got {n_ok} feasible and {n_bad} infeasible"
            )
        if self.method not in ("gpc", "svc"):
            raise ModelError(f"feasibility method must be 'gpc' or 'svc', got {self.method!r}")
        if not 0.0 < self.threshold < 1.0:
            raise ModelError(f"threshold must be in (0, 1), got {self.threshold}")
        self.low_, self.high_ = _range(A, self.bounds)
        S = (A - self.low_) / (self.high_ - self.low_)
        d = A.shape[1]
        if self.method == "gpc":
            kern = ConstantKernel(1.0, (1e-2, 1e3)) * RBF(np.full(d, 0.3), (1e-2, 1e2))
            clf = GaussianProcessClassifier(
                kern, n_restarts_optimizer=1, random_state=self.random_state
            )
        else:
            if min(n_ok, n_bad) < 5:
                raise ModelError(
                    "the SVC classifier needs at least 5 points of each class "
                    f"(got {n_ok} feasible, {n_bad} infeasible); use method='gpc'"
                )
            # Platt scaling by cross-validation (what SVC(probability=True) did internally)
            clf = CalibratedClassifierCV(
                SVC(C=self.C, kernel="rbf", gamma="scale", random_state=self.random_state),
                method="sigmoid",
                cv=min(5, n_ok, n_bad),
                ensemble=False,
            )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            clf.fit(S, yb.astype(int))
        self.classifier_ = clf
        self.features_ = cols
        self.X_train_ = A.copy()
        self.y_train_ = yb.copy()
        self._pos = int(np.flatnonzero(clf.classes_ == 1)[0])
        return self

    def predict_proba(self, X: Any) -> np.ndarray:
        """Probability that each row is feasible."""
        if not hasattr(self, "classifier_"):
            raise NotFittedModelError("this FeasibilityClassifier is not fitted yet")
        S = (_frame_matrix(X, self.features_) - self.low_) / (self.high_ - self.low_)
        return self.classifier_.predict_proba(S)[:, self._pos]

    def predict(self, X: Any) -> np.ndarray:
        """Boolean array: feasible rows."""
        return self.predict_proba(X) >= self.threshold

    def constraint(self, X: Any) -> np.ndarray:
        """Optimisation constraint value: ``P(feasible) - threshold`` (>= 0 feasible)."""
        return self.predict_proba(X) - self.threshold

    def __call__(self, X: Any) -> np.ndarray:
        return self.predict(X)

    def get_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """Settings and training data (refitted deterministically on load)."""
        return (
            {
                "class": "feasibility",
                "method": self.method,
                "threshold": self.threshold,
                "C": self.C,
                "random_state": self.random_state,
                "bounds": np.c_[self.low_, self.high_].tolist(),
                "features": self.features_,
            },
            {"X": self.X_train_, "y": self.y_train_.astype(np.int8)},
        )

    @classmethod
    def from_state(
        cls, meta: dict[str, Any], arrays: dict[str, np.ndarray]
    ) -> FeasibilityClassifier:
        """Rebuild from :meth:`get_state`."""
        X = arrays["X"]
        if meta.get("features"):
            X = pd.DataFrame(X, columns=meta["features"])
        return cls(
            meta["method"], meta["threshold"], meta["C"], meta["random_state"], meta["bounds"]
        ).fit(X, arrays["y"].astype(bool))
