"""Packed lookup tables for numba: bilinear interpolation, linear extrapolation, saturation.

The aviation diesel's tables (cylinder torque, fuel delivery, oil pressure, the ECU's rack
limit) are packed into one flat ``float64`` array and an ``int64`` index (one row per table:
offset, ``nx``, ``ny``). Each table is stored as ``x`` axis, ``y`` axis, ``z`` values
(row-major, ``z[j * nx + i]`` at ``(x[i], y[j])``), then its ``(z_low, z_high)`` bounds. A
lookup interpolates inside the grid, extrapolates linearly from the edge cell outside it and
then saturates to the bounds, as the reference's Simulink tables do. A curve is a table with
``ny = 1``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

from plant.errors import ConfigError


@dataclass(frozen=True)
class Table:
    """One lookup table ``z(x, y)`` (or a curve ``z(x)`` when ``y`` is None).

    Parameters
    ----------
    name : str
        Label, used in error messages.
    x, y : sequence of float
        Strictly increasing axes (``y`` None for a curve), at least 2 points each.
    z : array-like
        Values, shape ``(len(y), len(x))`` (``(len(x),)`` for a curve).
    low, high : float
        Saturation bounds of the result.
    """

    name: str
    x: Sequence[float]
    y: Sequence[float] | None
    z: object
    low: float = -np.inf
    high: float = np.inf

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Validated ``(x, y, z)`` arrays (``y = [0]`` and ``z`` 2-D for a curve)."""
        x = np.asarray(self.x, dtype=float)
        y = np.asarray([0.0] if self.y is None else self.y, dtype=float)
        z = np.asarray(self.z, dtype=float)
        if z.size == y.size * x.size:
            z = z.reshape(y.size, x.size)
        for axis, a in (("x", x), ("y", y)):
            if a.ndim != 1 or ((axis == "x" or self.y is not None) and a.size < 2):
                raise ConfigError(
                    f"table {self.name}: axis {axis} needs >= 2 points", key=self.name
                )
            if not np.all(np.isfinite(a)) or np.any(np.diff(a) <= 0):
                raise ConfigError(
                    f"table {self.name}: axis {axis} must be finite and strictly increasing",
                    key=self.name,
                )
        if z.shape != (y.size, x.size) or not np.all(np.isfinite(z)):
            raise ConfigError(
                f"table {self.name}: values must be finite, shape ({y.size}, {x.size})",
                key=self.name,
            )
        if not self.low <= self.high:
            raise ConfigError(f"table {self.name}: low > high", key=self.name)
        return x, y, z

    def __call__(self, x: float, y: float = 0.0) -> float:
        """Look the table up in Python (the same arithmetic as the kernel)."""
        flat, index = pack([self])
        return lookup(flat, index, 0, float(x), float(y))


def pack(tables: Sequence[Table]) -> tuple[np.ndarray, np.ndarray]:
    """Pack tables into ``(flat, index)`` for :func:`lookup`; table ``k`` is ``tables[k]``."""
    parts: list[np.ndarray] = []
    index = np.zeros((len(tables), 3), dtype=np.int64)
    off = 0
    for k, t in enumerate(tables):
        x, y, z = t.arrays()
        index[k] = (off, x.size, y.size)
        block = np.concatenate([x, y, z.ravel(), [t.low, t.high]])
        parts.append(block)
        off += block.size
    return np.concatenate(parts) if parts else np.zeros(0), index


@njit(cache=True)
def _seg(flat: np.ndarray, off: int, n: int, v: float) -> tuple[int, float]:
    """Cell ``i`` (``0 <= i <= n - 2``) and the (unclamped) fraction of ``v`` on an axis."""
    if n < 2:
        return 0, 0.0
    i = 0
    # short axes: a linear scan is faster than bisection
    while i < n - 2 and v >= flat[off + i + 1]:
        i += 1
    x0 = flat[off + i]
    return i, (v - x0) / (flat[off + i + 1] - x0)


@njit(cache=True)
def lookup(flat: np.ndarray, index: np.ndarray, k: int, x: float, y: float) -> float:
    """Table ``k`` at ``(x, y)``: bilinear inside, linear extrapolation outside, saturated."""
    off = index[k, 0]
    nx = index[k, 1]
    ny = index[k, 2]
    i, tx = _seg(flat, off, nx, x)
    z = off + nx + ny
    # a + t (b - a): exact where neighbouring values are equal (a flat limit stays flat)
    if ny < 2:
        a = flat[z + i]
        v = a + tx * (flat[z + i + 1] - a)
    else:
        j, ty = _seg(flat, off + nx, ny, y)
        r0 = z + j * nx + i
        r1 = r0 + nx
        v0 = flat[r0] + tx * (flat[r0 + 1] - flat[r0])
        v1 = flat[r1] + tx * (flat[r1 + 1] - flat[r1])
        v = v0 + ty * (v1 - v0)
    lim = z + nx * ny
    lo = flat[lim]
    hi = flat[lim + 1]
    if v < lo:
        return lo
    if v > hi:
        return hi
    return v
