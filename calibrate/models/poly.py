"""Polynomial response surfaces with stepwise term selection by PRESS.

The model is ordinary least squares on monomials of the inputs scaled to [-1, 1], of total
order 1..3, with or without interaction terms. With ``stepwise="press"`` terms are removed
or added one at a time (starting from the full model) while the PRESS statistic (the sum of
squared leave-one-out residuals, exact through the hat matrix of a thin QR factorisation)
decreases, as MathWorks MBC's "minimise PRESS" stepwise does.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy import linalg

from calibrate.models.base import Surrogate
from plant.errors import ModelError

log = logging.getLogger(__name__)


def monomial_exponents(d: int, order: int, interactions: bool = True) -> np.ndarray:
    """Exponent matrix (p, d) of all monomials of total order <= ``order``.

    Row 0 is the intercept; rows are sorted by total order, then lexicographically.
    Without ``interactions`` only pure powers of single inputs are kept.
    """
    rows: list[tuple[int, ...]] = []
    for total in range(order + 1):
        for combo in itertools.combinations_with_replacement(range(d), total):
            e = [0] * d
            for k in combo:
                e[k] += 1
            if not interactions and sum(1 for v in e if v) > 1:
                continue
            rows.append(tuple(e))
    return np.asarray(rows, dtype=np.int64).reshape(-1, d)


def design_matrix(U: np.ndarray, exponents: np.ndarray) -> np.ndarray:
    """Monomials of ``U`` (n, d) for each row of ``exponents`` (p, d) -> (n, p)."""
    n, d = U.shape
    p = exponents.shape[0]
    maxe = int(exponents.max()) if exponents.size else 0
    powers = np.ones((maxe + 1, n, d))
    for k in range(1, maxe + 1):
        powers[k] = powers[k - 1] * U
    M = np.ones((n, p))
    for j in range(d):
        M *= powers[exponents[:, j], :, j].T
    return M


def _press(M: np.ndarray, z: np.ndarray) -> float:
    n, p = M.shape
    if p >= n:
        return float("inf")
    Q, R = np.linalg.qr(M)
    dr = np.abs(np.diag(R))
    if dr.min() <= 1e-10 * max(dr.max(), 1e-300):
        return float("inf")
    b = linalg.solve_triangular(R, Q.T @ z)
    e = z - M @ b
    h = np.einsum("ij,ij->i", Q, Q)
    if np.any(h >= 1.0 - 1e-10):
        return float("inf")
    return float(np.sum((e / (1.0 - h)) ** 2))


class PolynomialSurrogate(Surrogate):
    """Polynomial response surface (order 1-3, interactions, stepwise by PRESS).

    Parameters
    ----------
    order : int, default 2
        Total polynomial order, 1 to 3.
    interactions : bool, default True
        Include products of different inputs.
    stepwise : {"press", "none"}, default "press"
        Term selection: greedy removal / addition of single terms while PRESS decreases.
    max_steps : int, default 60
        Upper bound on stepwise moves.
    transform : {"none", "log", "boxcox"}
        Output transform.
    bounds : sequence of (low, high), optional
        Input ranges for scaling (default: the data range).

    Attributes
    ----------
    exponents_ : ndarray (p, d)
        Exponents of the selected terms.
    coef_ : ndarray (p,)
        Coefficients of the selected terms (inputs scaled to [-1, 1], transformed output).
    press_ : float
        PRESS of the selected model (transformed output).
    sigma_ : float
        Residual standard deviation (transformed output).
    """

    kind = "poly"

    def __init__(
        self,
        order: int = 2,
        interactions: bool = True,
        stepwise: str = "press",
        max_steps: int = 60,
        transform: str = "none",
        bounds: Sequence[Sequence[float]] | None = None,
    ) -> None:
        super().__init__(transform=transform, bounds=bounds)
        self.order = order
        self.interactions = interactions
        self.stepwise = stepwise
        self.max_steps = max_steps

    @property
    def has_std(self) -> bool:
        return True

    def _min_points(self, d: int) -> int:
        self._check_settings()
        return int(monomial_exponents(d, self.order, self.interactions).shape[0]) + 1

    def _check_settings(self) -> None:
        if self.order not in (1, 2, 3):
            raise ModelError(f"polynomial order must be 1, 2 or 3, got {self.order!r}")
        if self.stepwise not in ("press", "none"):
            raise ModelError(f"stepwise must be 'press' or 'none', got {self.stepwise!r}")

    def _fit(self, Xs: np.ndarray, z: np.ndarray) -> None:
        U = 2.0 * Xs - 1.0
        full = monomial_exponents(Xs.shape[1], self.order, self.interactions)
        Mfull = design_matrix(U, full)
        active = np.ones(full.shape[0], dtype=bool)
        best = _press(Mfull, z)
        if self.stepwise == "press":
            for _ in range(int(self.max_steps)):
                move, move_press = None, best
                for j in range(1, full.shape[0]):
                    trial = active.copy()
                    trial[j] = not trial[j]
                    pr = _press(Mfull[:, trial], z)
                    if pr < move_press * (1.0 - 1e-9):
                        move, move_press = j, pr
                if move is None:
                    break
                active[move] = not active[move]
                best = move_press
            log.debug("stepwise kept %d of %d terms, PRESS %.4g", active.sum(), active.size, best)
        M = Mfull[:, active]
        Q, R = np.linalg.qr(M)
        b = linalg.solve_triangular(R, Q.T @ z)
        e = z - M @ b
        h = np.einsum("ij,ij->i", Q, Q)
        n, p = M.shape
        self.exponents_ = full[active]
        self.coef_ = b
        self.Rinv_ = linalg.solve_triangular(R, np.eye(p))
        self.press_ = best
        self.sigma_ = float(np.sqrt(np.sum(e**2) / max(n - p, 1)))
        self.leverage_ = h
        self._z_loo = z - e / np.maximum(1.0 - h, 1e-12)

    def _predict(self, Xs: np.ndarray, return_std: bool) -> tuple[np.ndarray, np.ndarray | None]:
        M = design_matrix(2.0 * Xs - 1.0, self.exponents_)
        z = M @ self.coef_
        if not return_std:
            return z, None
        v = M @ self.Rinv_
        return z, self.sigma_ * np.sqrt(np.einsum("ij,ij->i", v, v))

    def _loo(self) -> np.ndarray:
        return self._z_loo

    def terms(self, names: Sequence[str] | None = None) -> list[str]:
        """Readable names of the selected terms (``"1"``, ``"soi_deg"``, ``"egr_pct^2"``...)."""
        self._check_fitted()
        d = self.exponents_.shape[1]
        if names is None:
            names = (
                list(self.feature_names_in_)
                if hasattr(self, "feature_names_in_")
                else [f"x{i}" for i in range(d)]
            )
        out = []
        for row in self.exponents_:
            parts = [names[k] + (f"^{e}" if e > 1 else "") for k, e in enumerate(row) if e]
            out.append("*".join(parts) if parts else "1")
        return out

    def _get_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        return (
            {"press": self.press_, "sigma": self.sigma_},
            {
                "exponents": self.exponents_,
                "coef": self.coef_,
                "Rinv": self.Rinv_,
                "leverage": self.leverage_,
                "z_loo": self._z_loo,
            },
        )

    def _set_state(self, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        self.press_ = float(meta["press"])
        self.sigma_ = float(meta["sigma"])
        self.exponents_ = arrays["exponents"].astype(np.int64)
        self.coef_ = arrays["coef"]
        self.Rinv_ = arrays["Rinv"]
        self.leverage_ = arrays["leverage"]
        self._z_loo = arrays["z_loo"]
