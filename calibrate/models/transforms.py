"""Output transforms for surrogate models: none, log and Box-Cox.

A model is fitted to ``z = T(y)`` and predicts ``y = T^-1(z)``. Uncertainty is mapped back
by the delta method (``sd_y = |dT^-1/dz| * sd_z``), which is exact to first order.
"""

from __future__ import annotations

import logging
from typing import Literal

import numpy as np
from scipy import special, stats

from plant.errors import ModelError

log = logging.getLogger(__name__)

TransformKind = Literal["none", "log", "boxcox"]
KINDS: tuple[str, ...] = ("none", "log", "boxcox")


class OutputTransform:
    """A monotone transform of the response, fitted to the training targets.

    Parameters
    ----------
    kind : {"none", "log", "boxcox"}
        ``log`` needs strictly positive targets; ``boxcox`` estimates its exponent by maximum
        likelihood (:func:`scipy.stats.boxcox`) unless ``lmbda`` is given. Both shift the
        targets by ``offset`` first (``y + offset`` must be positive).
    lmbda : float, optional
        Fixed Box-Cox exponent.
    offset : float, default 0.0
        Added to the targets before the transform.

    Attributes
    ----------
    lmbda_ : float
        The Box-Cox exponent used (``0.0`` for ``log``, ``nan`` for ``none``).
    """

    def __init__(
        self, kind: TransformKind = "none", lmbda: float | None = None, offset: float = 0.0
    ) -> None:
        self.kind = kind
        self.lmbda = lmbda
        self.offset = offset

    def fit(self, y: np.ndarray) -> OutputTransform:
        """Check the targets and estimate the Box-Cox exponent."""
        if self.kind not in KINDS:
            raise ModelError(f"unknown output transform {self.kind!r}; valid: {', '.join(KINDS)}")
        y = np.asarray(y, dtype=float) + self.offset
        if self.kind == "none":
            self.lmbda_ = float("nan")
        else:
            bad = np.flatnonzero(~(y > 0))
            if bad.size:
                raise ModelError(
                    f"{self.kind} transform needs positive targets (after offset "
                    f"{self.offset}); {bad.size} are not, e.g. index {int(bad[0])} = "
                    f"{y[bad[0]] - self.offset!r}"
                )
            if self.kind == "log":
                self.lmbda_ = 0.0
            elif self.lmbda is not None:
                self.lmbda_ = float(self.lmbda)
            elif np.ptp(y) == 0:
                self.lmbda_ = 1.0
            else:
                _, lm = stats.boxcox(y)
                # keep the exponent in a sane range; extreme values make the inverse unstable
                self.lmbda_ = float(np.clip(lm, -2.0, 3.0))
        return self

    def transform(self, y: np.ndarray) -> np.ndarray:
        """``z = T(y)``."""
        y = np.asarray(y, dtype=float)
        if self.kind == "none":
            return y.copy()
        yy = y + self.offset
        if self.kind == "log":
            return np.log(yy)
        return special.boxcox(yy, self.lmbda_)

    def inverse(self, z: np.ndarray) -> np.ndarray:
        """``y = T^-1(z)``; values outside the transform's range map to its edge."""
        z = np.asarray(z, dtype=float)
        if self.kind == "none":
            return z.copy()
        if self.kind == "log":
            return np.exp(np.minimum(z, 700.0)) - self.offset
        lm = self.lmbda_
        if lm == 0.0:
            return np.exp(np.minimum(z, 700.0)) - self.offset
        base = np.maximum(1.0 + lm * z, 1e-300)
        return base ** (1.0 / lm) - self.offset

    def inverse_derivative(self, z: np.ndarray) -> np.ndarray:
        """``dT^-1/dz`` at ``z`` (for the delta-method standard deviation)."""
        z = np.asarray(z, dtype=float)
        if self.kind == "none":
            return np.ones_like(z)
        lm = self.lmbda_
        if self.kind == "log" or lm == 0.0:
            return np.exp(np.minimum(z, 700.0))
        base = np.maximum(1.0 + lm * z, 1e-300)
        return base ** (1.0 / lm - 1.0)

    def inverse_std(self, z: np.ndarray, sd_z: np.ndarray) -> np.ndarray:
        """Standard deviation in the response's units (delta method)."""
        return np.abs(self.inverse_derivative(z)) * np.asarray(sd_z, dtype=float)

    def get_state(self) -> dict[str, float | str | None]:
        """JSON-able state."""
        lm = getattr(self, "lmbda_", None)
        return {
            "kind": self.kind,
            "lmbda": self.lmbda,
            "offset": self.offset,
            "lmbda_": None if lm is None or np.isnan(lm) else float(lm),
        }

    @classmethod
    def from_state(cls, state: dict) -> OutputTransform:
        """Rebuild from :meth:`get_state`."""
        t = cls(state["kind"], state.get("lmbda"), float(state.get("offset", 0.0)))
        lm = state.get("lmbda_")
        t.lmbda_ = float("nan") if lm is None else float(lm)
        return t
