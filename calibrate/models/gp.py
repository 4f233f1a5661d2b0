"""Gaussian-process regression with an ARD Matern 5/2 kernel plus white noise.

The hyperparameters (signal variance, one length scale per input, noise level) are found by
scikit-learn's :class:`~sklearn.gaussian_process.GaussianProcessRegressor` (maximum marginal
likelihood with ``n_restarts`` random restarts) on the inputs scaled to [0, 1] and the targets
normalised to zero mean and unit variance.

Large data sets: the marginal-likelihood optimisation costs O(n^3) per iteration, so for more
than ``max_hyper_points`` points the hyperparameters are fitted on a seeded random subset of
that size; the model is then conditioned once on *all* points with the kernel fixed (one
Cholesky factorisation, O(n^3) once). For 4000 x 6 this takes well under two minutes on two
cores instead of hours, and loses little: the hyperparameters of a smooth response are
well determined by ~1000 points. The restarts run on a nested subset of 250 points first;
the optimum found there starts a single run on the full subset (coarse to fine).

Prediction of the mean uses a compiled (numba, parallel) kernel sum written so that it
vectorises (an arithmetic ``exp``), about 10^5 points a second against 4000 training
points; the standard deviation (the latent function's, noise excluded: the model's own
uncertainty) uses the Cholesky factor and is computed on request.

Leave-one-out predictions are exact in closed form for the fixed hyperparameters
(Rasmussen & Williams 2006, eq. 5.12): ``mu_-i = y_i - alpha_i / [K^-1]_ii``.
"""

from __future__ import annotations

import logging
import math
import warnings
from collections.abc import Sequence
from typing import Any

import numba
import numpy as np
from scipy import linalg
from scipy.spatial.distance import cdist
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel
from threadpoolctl import threadpool_limits

from calibrate.models.base import Surrogate
from plant.errors import ModelError

log = logging.getLogger(__name__)

_SQRT5 = math.sqrt(5.0)


@numba.njit(inline="always", fastmath=True, cache=True)
def _expneg(q: float) -> float:  # pragma: no cover - jitted
    """``exp(-q)`` for ``q >= 0`` in plain arithmetic, so the kernel loop vectorises.

    ``exp(-q) = (exp(-q / 1024))^1024`` with a degree-7 Taylor polynomial for the small
    argument and ten squarings: relative error below 1e-12 for ``q <= 40`` (where the
    kernel value is above 4e-18); larger ``q`` underflow gracefully towards 0.
    """
    t = q * (1.0 / 1024.0)
    e = 1.0 - t * (
        1.0
        - t
        * (
            0.5
            - t
            * (1.0 / 6.0 - t * (1.0 / 24.0 - t * (1.0 / 120.0 - t * (1.0 / 720.0 - t / 5040.0))))
        )
    )
    for _ in range(10):
        e = e * e
    return e


@numba.njit(inline="always", fastmath=True, cache=True)
def _row_sum(
    xs: np.ndarray, At: np.ndarray, alpha: np.ndarray, r2: np.ndarray
) -> float:  # pragma: no cover - jitted
    d, n = At.shape
    r2[:] = 0.0
    for k in range(d):
        xk = xs[k]
        for j in range(n):
            t = xk - At[k, j]
            r2[j] += t * t
    s = 0.0
    for j in range(n):
        q = math.sqrt(5.0 * r2[j])
        s += alpha[j] * (1.0 + q + q * q / 3.0) * _expneg(q)
    return s


@numba.njit(parallel=True, fastmath=True, cache=True)
def _matern52_mean(
    Xq: np.ndarray, At: np.ndarray, inv_ls: np.ndarray, alpha: np.ndarray, c: float
) -> np.ndarray:  # pragma: no cover - jitted
    """``c * sum_j alpha_j k(x_i, x_j)`` for each query row; ``At`` = scaled training, (d, n)."""
    m = Xq.shape[0]
    n = At.shape[1]
    out = np.empty(m)
    for i in numba.prange(m):
        r2 = np.empty(n)
        out[i] = c * _row_sum(Xq[i] * inv_ls, At, alpha, r2)
    return out


@numba.njit(fastmath=True, cache=True)
def _matern52_mean_serial(
    Xq: np.ndarray, At: np.ndarray, inv_ls: np.ndarray, alpha: np.ndarray, c: float
) -> np.ndarray:  # pragma: no cover
    m = Xq.shape[0]
    n = At.shape[1]
    out = np.empty(m)
    r2 = np.empty(n)
    for i in range(m):
        out[i] = c * _row_sum(Xq[i] * inv_ls, At, alpha, r2)
    return out


#: below this many kernel evaluations the serial kernel sum is used (thread start-up and
#: synchronisation cost more than they save, especially on a loaded machine)
_PARALLEL_MIN = 200_000
#: up to this many training points the inverse Cholesky factor is kept for fast std
_LINV_MAX = 3000
#: hyperparameter fits on at most this many points use a single BLAS thread
_SMALL_FIT = 400
#: hyperparameter subsets larger than twice this start with restarts on this many points
_COARSE_POINTS = 250


def matern52(A: np.ndarray, B: np.ndarray, length_scale: np.ndarray, constant: float) -> np.ndarray:
    """ARD Matern 5/2 covariance matrix between the rows of ``A`` and ``B``."""
    q = _SQRT5 * cdist(A / length_scale, B / length_scale)
    return constant * (1.0 + q + q * q / 3.0) * np.exp(-q)


class GaussianProcessSurrogate(Surrogate):
    """Gaussian process with ARD Matern(nu=2.5) + WhiteKernel, normalised targets, restarts.

    Parameters
    ----------
    n_restarts : int, default 2
        Extra random restarts of the marginal-likelihood optimiser.
    max_hyper_points : int, default 800
        Above this many points the hyperparameters are fitted on a seeded subset of this size
        (see the module notes); the model is then conditioned on all points.
    normalize_y : bool, default True
        Normalise the (transformed) targets to zero mean, unit variance before fitting.
    noise_bounds : (float, float), default (1e-9, 1.0)
        Bounds of the white-noise level (normalised units).
    length_scale_bounds : (float, float), default (1e-2, 1e3)
        Bounds of each length scale (inputs scaled to [0, 1]).
    random_state : int, default 0
        Seed of the restarts and of the subset.
    transform, bounds
        See :class:`~calibrate.models.base.Surrogate`.

    Attributes
    ----------
    length_scale_ : ndarray (d,)
        Fitted length scales (scaled inputs).
    constant_ : float
        Fitted signal variance (normalised units).
    noise_ : float
        Fitted noise variance (normalised units).
    alpha_ : ndarray (n,)
        ``K^-1 (y - mean) / std``.
    log_marginal_likelihood_ : float
        At the optimum, on the points used for the hyperparameters.
    n_hyper_points_ : int
        Number of points the hyperparameters were fitted on.
    """

    kind = "gp"

    def __init__(
        self,
        n_restarts: int = 2,
        max_hyper_points: int = 800,
        normalize_y: bool = True,
        noise_bounds: Sequence[float] = (1e-9, 1.0),
        length_scale_bounds: Sequence[float] = (1e-2, 1e3),
        random_state: int = 0,
        transform: str = "none",
        bounds: Sequence[Sequence[float]] | None = None,
    ) -> None:
        super().__init__(transform=transform, bounds=bounds)
        self.n_restarts = n_restarts
        self.max_hyper_points = max_hyper_points
        self.normalize_y = normalize_y
        self.noise_bounds = noise_bounds
        self.length_scale_bounds = length_scale_bounds
        self.random_state = random_state

    @property
    def has_std(self) -> bool:
        return True

    def _min_points(self, d: int) -> int:
        return max(5, d + 2)

    def _fit(self, Xs: np.ndarray, z: np.ndarray) -> None:
        n, d = Xs.shape
        if self.normalize_y:
            mu = float(z.mean())
            sd = float(z.std())
            sd = sd if sd > 0 else 1.0
        else:
            mu, sd = 0.0, 1.0
        zn = (z - mu) / sd
        if self.max_hyper_points < 10:
            raise ModelError(f"max_hyper_points must be at least 10, got {self.max_hyper_points}")
        rng = np.random.default_rng(self.random_state)
        if n > self.max_hyper_points:
            idx = np.sort(rng.choice(n, int(self.max_hyper_points), replace=False))
        else:
            idx = np.arange(n)
        kernel = ConstantKernel(1.0, (1e-3, 1e3)) * Matern(
            length_scale=np.full(d, 0.5),
            length_scale_bounds=tuple(self.length_scale_bounds),
            nu=2.5,
        ) + WhiteKernel(1e-4, tuple(self.noise_bounds))
        restarts = int(self.n_restarts)
        if idx.size > 2 * _COARSE_POINTS:
            # coarse to fine: the restarts on a small nested subset, then one run on the
            # full subset started from the coarse optimum
            coarse = np.sort(rng.choice(idx, _COARSE_POINTS, replace=False))
            kernel = self._ml_fit(kernel, Xs[coarse], zn[coarse], restarts).kernel_
            restarts = 0
        gpr = self._ml_fit(kernel, Xs[idx], zn[idx], restarts)
        k = gpr.kernel_
        self.constant_ = float(k.k1.k1.constant_value)
        self.length_scale_ = np.atleast_1d(np.asarray(k.k1.k2.length_scale, dtype=float))
        if self.length_scale_.size == 1:
            self.length_scale_ = np.full(d, float(self.length_scale_[0]))
        self.noise_ = float(k.k2.noise_level)
        self.log_marginal_likelihood_ = float(gpr.log_marginal_likelihood_value_)
        self.n_hyper_points_ = int(idx.size)
        self.y_mean_ = mu
        self.y_std_ = sd
        self.Xs_ = np.ascontiguousarray(Xs)
        self._condition(zn)
        log.debug(
            "GP fitted on %d points (%d for hyperparameters): ls=%s noise=%.3g",
            n,
            idx.size,
            np.round(self.length_scale_, 3),
            self.noise_,
        )

    def _ml_fit(
        self, kernel: Any, X: np.ndarray, z: np.ndarray, restarts: int
    ) -> GaussianProcessRegressor:
        """Maximum-marginal-likelihood fit of the kernel hyperparameters."""
        gpr = GaussianProcessRegressor(
            kernel=kernel,
            normalize_y=False,
            n_restarts_optimizer=restarts,
            random_state=int(self.random_state),
            alpha=1e-10,
        )
        # small problems run faster on one BLAS thread (no thread start-up / spinning)
        limit = 1 if X.shape[0] <= _SMALL_FIT else None
        with warnings.catch_warnings(), threadpool_limits(limits=limit, user_api="blas"):
            warnings.simplefilter("ignore", ConvergenceWarning)
            gpr.fit(X, z)
        return gpr

    def _kernel_train(self) -> np.ndarray:
        K = matern52(self.Xs_, self.Xs_, self.length_scale_, self.constant_)
        K[np.diag_indices_from(K)] += self.noise_ + 1e-10
        return K

    def _condition(self, zn: np.ndarray) -> None:
        K = self._kernel_train()
        try:
            L = linalg.cholesky(K, lower=True, check_finite=False)
        except linalg.LinAlgError:
            raise ModelError(
                "GP covariance matrix is not positive definite (duplicate points with zero noise?)"
            ) from None
        self._L = L
        self._Linv = None
        self._At = None
        self.alpha_ = linalg.cho_solve((L, True), zn, check_finite=False)
        self._kinv_diag = None

    def _chol(self) -> np.ndarray:
        if getattr(self, "_L", None) is None:
            self._L = linalg.cholesky(self._kernel_train(), lower=True, check_finite=False)
        return self._L

    def _predict(self, Xs: np.ndarray, return_std: bool) -> tuple[np.ndarray, np.ndarray | None]:
        Xq = np.ascontiguousarray(Xs, dtype=float)
        n = self.Xs_.shape[0]
        kern = _matern52_mean if Xq.shape[0] * n >= _PARALLEL_MIN else _matern52_mean_serial
        inv_ls = 1.0 / self.length_scale_
        if getattr(self, "_At", None) is None:
            self._At = np.ascontiguousarray((self.Xs_ * inv_ls).T)
        mean = kern(Xq, self._At, inv_ls, self.alpha_, self.constant_)
        z = self.y_mean_ + self.y_std_ * mean
        if not return_std:
            return z, None
        var = np.empty(Xq.shape[0])
        step = max(1, int(2e7 // max(n, 1)))
        Linv = self._linv() if n <= _LINV_MAX else None
        L = self._chol() if Linv is None else None
        for a in range(0, Xq.shape[0], step):
            Ks = matern52(Xq[a : a + step], self.Xs_, self.length_scale_, self.constant_)
            if Linv is not None:
                v = Ks @ Linv.T
                var[a : a + step] = self.constant_ - np.einsum("ij,ij->i", v, v)
            else:
                v = linalg.solve_triangular(L, Ks.T, lower=True, check_finite=False)
                var[a : a + step] = self.constant_ - np.einsum("ij,ij->j", v, v)
        return z, self.y_std_ * np.sqrt(np.maximum(var, 0.0))

    def _linv(self) -> np.ndarray:
        if getattr(self, "_Linv", None) is None:
            L = self._chol()
            self._Linv = linalg.solve_triangular(
                L, np.eye(L.shape[0]), lower=True, check_finite=False
            )
        return self._Linv

    def kinv_diag(self) -> np.ndarray:
        """Diagonal of the inverse training covariance (normalised units)."""
        if getattr(self, "_kinv_diag", None) is None:
            Linv = self._linv()
            self._kinv_diag = np.einsum("ij,ij->j", Linv, Linv)
        return self._kinv_diag

    def _loo(self) -> np.ndarray:
        zn = (self.transform_.transform(self.y_train_) - self.y_mean_) / self.y_std_
        loo_n = zn - self.alpha_ / self.kinv_diag()
        return self.y_mean_ + self.y_std_ * loo_n

    def _get_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        meta = {
            "constant": self.constant_,
            "noise": self.noise_,
            "length_scale": [float(v) for v in self.length_scale_],
            "y_mean": self.y_mean_,
            "y_std": self.y_std_,
            "log_marginal_likelihood": self.log_marginal_likelihood_,
            "n_hyper_points": self.n_hyper_points_,
        }
        return meta, {"Xs": self.Xs_, "alpha": self.alpha_}

    def _set_state(self, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        self.constant_ = float(meta["constant"])
        self.noise_ = float(meta["noise"])
        self.length_scale_ = np.asarray(meta["length_scale"], dtype=float)
        self.y_mean_ = float(meta["y_mean"])
        self.y_std_ = float(meta["y_std"])
        self.log_marginal_likelihood_ = float(meta["log_marginal_likelihood"])
        self.n_hyper_points_ = int(meta["n_hyper_points"])
        self.Xs_ = np.ascontiguousarray(arrays["Xs"], dtype=float)
        self.alpha_ = np.asarray(arrays["alpha"], dtype=float)
        self._L = None
        self._Linv = None
        self._At = None
        self._kinv_diag = None
