"""Radial-basis-function models (scipy's RBFInterpolator) with smoothing chosen by CV.

The interpolant (thin-plate spline by default, with a linear polynomial tail) is fitted to
the normalised, transformed targets on inputs scaled to [0, 1]. The smoothing parameter is
chosen from a log grid by cross-validation: leave-one-out in closed form for up to
``loo_max_points`` points (the fit is a linear smoother ``z_hat = H z`` of penalised least
squares type, so the leave-one-out residual is ``(z_i - (Hz)_i) / (1 - H_ii)``; ``H`` comes
from one fit with the identity as right-hand side), otherwise seeded k-fold CV.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.interpolate import RBFInterpolator

from calibrate.models.base import Surrogate
from plant.errors import ModelError

log = logging.getLogger(__name__)

DEFAULT_GRID: tuple[float, ...] = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 3e-2, 1e-1, 3e-1, 1.0, 3.0)


class RBFSurrogate(Surrogate):
    """RBF model with smoothing chosen by cross-validation.

    Parameters
    ----------
    kernel : str, default "thin_plate_spline"
        Any kernel of :class:`scipy.interpolate.RBFInterpolator`.
    epsilon : float, default 1.0
        Shape parameter (needed by the scale-dependent kernels).
    degree : int, default 1
        Degree of the polynomial tail.
    smoothing : float or None, default None
        Fixed smoothing; ``None`` chooses it from ``grid`` by cross-validation.
    grid : sequence of float, optional
        Candidate smoothing values (default :data:`DEFAULT_GRID`).
    cv_folds : int, default 5
        Folds for k-fold CV when there are more than ``loo_max_points`` points.
    loo_max_points : int, default 1500
        Up to this many points the smoothing is chosen by closed-form leave-one-out.
    random_state : int, default 0
        Seed of the k-fold split.
    transform, bounds
        See :class:`~calibrate.models.base.Surrogate`.

    Attributes
    ----------
    smoothing_ : float
        The smoothing used.
    cv_scores_ : dict
        Cross-validated RMSE (normalised units) per candidate smoothing.
    """

    kind = "rbf"

    def __init__(
        self,
        kernel: str = "thin_plate_spline",
        epsilon: float = 1.0,
        degree: int = 1,
        smoothing: float | None = None,
        grid: Sequence[float] | None = None,
        cv_folds: int = 5,
        loo_max_points: int = 1500,
        random_state: int = 0,
        transform: str = "none",
        bounds: Sequence[Sequence[float]] | None = None,
    ) -> None:
        super().__init__(transform=transform, bounds=bounds)
        self.kernel = kernel
        self.epsilon = epsilon
        self.degree = degree
        self.smoothing = smoothing
        self.grid = grid
        self.cv_folds = cv_folds
        self.loo_max_points = loo_max_points
        self.random_state = random_state

    def _min_points(self, d: int) -> int:
        from math import comb

        return comb(d + max(int(self.degree), 0), d) + 1

    def _interp(self, Xs: np.ndarray, d: np.ndarray, smoothing: float) -> RBFInterpolator:
        try:
            return RBFInterpolator(
                Xs,
                d,
                kernel=self.kernel,
                epsilon=self.epsilon,
                degree=self.degree,
                smoothing=smoothing,
            )
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise ModelError(f"RBF fit failed: {exc}") from None

    def _hat(self, Xs: np.ndarray, smoothing: float) -> np.ndarray:
        n = Xs.shape[0]
        return self._interp(Xs, np.eye(n), smoothing)(Xs)

    def _loo_from_hat(self, H: np.ndarray, zn: np.ndarray) -> np.ndarray:
        h = np.clip(np.diag(H), None, 1.0 - 1e-12)
        return zn - (zn - H @ zn) / (1.0 - h)

    def _fit(self, Xs: np.ndarray, z: np.ndarray) -> None:
        n = Xs.shape[0]
        mu, sd = float(z.mean()), float(z.std())
        sd = sd if sd > 0 else 1.0
        zn = (z - mu) / sd
        grid = (
            [float(self.smoothing)]
            if self.smoothing is not None
            else list(self.grid or DEFAULT_GRID)
        )
        if any(not s >= 0 for s in grid):
            raise ModelError(f"RBF smoothing values must be >= 0, got {grid}")
        scores: dict[float, float] = {}
        hats: dict[float, np.ndarray] = {}
        if n <= self.loo_max_points:
            for s in grid:
                H = self._hat(Xs, max(s, 1e-12))
                hats[s] = H
                scores[s] = float(np.sqrt(np.mean((zn - self._loo_from_hat(H, zn)) ** 2)))
        elif len(grid) == 1:
            scores[grid[0]] = float("nan")
        else:
            rng = np.random.default_rng(self.random_state)
            folds = np.array_split(rng.permutation(n), int(self.cv_folds))
            for s in grid:
                err = np.empty(n)
                for f in folds:
                    keep = np.ones(n, dtype=bool)
                    keep[f] = False
                    err[f] = zn[f] - self._interp(Xs[keep], zn[keep], s)(Xs[f])
                scores[s] = float(np.sqrt(np.mean(err**2)))
        best = min(scores, key=lambda s: (np.nan_to_num(scores[s], nan=0.0), s))
        self.smoothing_ = float(best)
        self.cv_scores_ = scores
        self.y_mean_, self.y_std_ = mu, sd
        self.Xs_ = Xs.copy()
        self._zn = zn
        self._rbf = self._interp(Xs, zn, max(self.smoothing_, 1e-12))
        self._z_loo = (mu + sd * self._loo_from_hat(hats[best], zn)) if best in hats else None
        log.debug("RBF smoothing %.3g chosen (scores %s)", best, scores)

    def _predict(self, Xs: np.ndarray, return_std: bool) -> tuple[np.ndarray, np.ndarray | None]:
        return self.y_mean_ + self.y_std_ * self._rbf(Xs), None

    def _loo(self) -> np.ndarray:
        if self._z_loo is None:
            H = self._hat(self.Xs_, max(self.smoothing_, 1e-12))
            self._z_loo = self.y_mean_ + self.y_std_ * self._loo_from_hat(H, self._zn)
        return self._z_loo

    def _get_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        meta = {
            "smoothing": self.smoothing_,
            "y_mean": self.y_mean_,
            "y_std": self.y_std_,
            "cv_scores": [[k, (None if np.isnan(v) else v)] for k, v in self.cv_scores_.items()],
        }
        arrays = {"Xs": self.Xs_, "zn": self._zn}
        if self._z_loo is not None:
            arrays["z_loo"] = self._z_loo
        return meta, arrays

    def _set_state(self, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        self.smoothing_ = float(meta["smoothing"])
        self.y_mean_ = float(meta["y_mean"])
        self.y_std_ = float(meta["y_std"])
        self.cv_scores_ = {
            float(k): (float("nan") if v is None else float(v)) for k, v in meta["cv_scores"]
        }
        self.Xs_ = arrays["Xs"]
        self._zn = arrays["zn"]
        self._z_loo = arrays.get("z_loo")
        self._rbf = self._interp(self.Xs_, self._zn, max(self.smoothing_, 1e-12))
