"""Map filling: ECU maps over speed x torque breakpoints from the optimum settings.

Each factor's map ``Z`` (one row per torque breakpoint, one column per speed breakpoint, the
:mod:`plant.ecu.caldata` convention) is the regularised least-squares solution of

    minimise  sum_i w_i (B_i . z - v_i)^2 + smoothing * E(z)

where ``B_i`` holds the bilinear-interpolation weights of operating point ``i`` (as the ECU
looks maps up), ``v_i`` the optimum setting there, and ``E`` the thin-plate bending energy
of the map on axes normalised to [0, 1] (second differences along speed and torque and the
mixed difference, weighted by cell size). Values are normalised by the factor range, so
``smoothing`` is dimensionless. Subject to:

- the factor bounds (box constraints; :func:`scipy.optimize.lsq_linear`);
- optional gradient limits ``|dZ/dspeed| <= g_x``, ``|dZ/dtorque| <= g_y`` (per rpm, per Nm)
  and monotonicity along either axis (then a quadratic program solved by SLSQP from the
  box-constrained solution).

Cells where the unconstrained solution lies outside the factor bounds are reported as
clamped (label, cell, breakpoint, unclamped value, bound).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
from scipy import optimize

from calibrate.startcal import FACTOR_LABELS
from plant.errors import ConfigError, OptimisationError

log = logging.getLogger(__name__)

#: Default label name of each factor's map (the plant ECU's labels).
DEFAULT_LABELS: dict[str, str] = FACTOR_LABELS


def _axis_weights(axis: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left index and fraction of ``q`` on ``axis`` (clamped at the ends, like the ECU)."""
    qc = np.clip(q, axis[0], axis[-1])
    i = np.clip(np.searchsorted(axis, qc, side="right") - 1, 0, axis.size - 2)
    t = (qc - axis[i]) / (axis[i + 1] - axis[i])
    return i, t


def interpolation_matrix(
    x_bp: np.ndarray, y_bp: np.ndarray, xq: np.ndarray, yq: np.ndarray
) -> np.ndarray:
    """Bilinear interpolation weights (m, ny*nx) of query points on a map (row-major z)."""
    nx, ny = x_bp.size, y_bp.size
    m = xq.size
    B = np.zeros((m, ny * nx))
    if nx == 1 or ny == 1:
        raise ConfigError("a map needs at least two breakpoints on each axis")
    i, tx = _axis_weights(x_bp, xq)
    j, ty = _axis_weights(y_bp, yq)
    r = np.arange(m)
    B[r, j * nx + i] += (1 - tx) * (1 - ty)
    B[r, j * nx + i + 1] += tx * (1 - ty)
    B[r, (j + 1) * nx + i] += (1 - tx) * ty
    B[r, (j + 1) * nx + i + 1] += tx * ty
    return B


def _second_difference_row(
    size: int, cells: tuple[int, int, int], h1: float, h2: float
) -> np.ndarray:
    """Row of the second difference over three consecutive ``cells`` spaced ``h1``, ``h2``."""
    r = np.zeros(size)
    c = 2.0 / (h1 + h2)
    r[cells[0]] = c / h1
    r[cells[1]] = -c * (1 / h1 + 1 / h2)
    r[cells[2]] = c / h2
    return r


def bending_matrix(x_bp: np.ndarray, y_bp: np.ndarray) -> np.ndarray:
    """Rows whose squared sum approximates the thin-plate bending energy of the map."""
    nx, ny = x_bp.size, y_bp.size
    u = (x_bp - x_bp[0]) / (x_bp[-1] - x_bp[0])
    v = (y_bp - y_bp[0]) / (y_bp[-1] - y_bp[0])
    hu, hv = np.diff(u), np.diff(v)
    rows = []

    def idx(j: int, i: int) -> int:
        return j * nx + i

    # cell "area" of a node for the quadrature
    au = np.r_[hu[0] / 2, (hu[:-1] + hu[1:]) / 2, hu[-1] / 2]
    av = np.r_[hv[0] / 2, (hv[:-1] + hv[1:]) / 2, hv[-1] / 2]
    for j in range(ny):
        for i in range(1, nx - 1):
            cells = (idx(j, i - 1), idx(j, i), idx(j, i + 1))
            r = _second_difference_row(nx * ny, cells, hu[i - 1], hu[i])
            rows.append(r * np.sqrt(au[i] * av[j]))
    for i in range(nx):
        for j in range(1, ny - 1):
            cells = (idx(j - 1, i), idx(j, i), idx(j + 1, i))
            r = _second_difference_row(nx * ny, cells, hv[j - 1], hv[j])
            rows.append(r * np.sqrt(au[i] * av[j]))
    for j in range(ny - 1):
        for i in range(nx - 1):
            r = np.zeros(nx * ny)
            s = 1.0 / (hu[i] * hv[j])
            r[idx(j, i)], r[idx(j, i + 1)] = s, -s
            r[idx(j + 1, i)], r[idx(j + 1, i + 1)] = -s, s
            rows.append(r * np.sqrt(2.0 * hu[i] * hv[j]))
    return np.asarray(rows).reshape(-1, nx * ny)


@dataclass
class MapFill:
    """A filled map.

    Attributes
    ----------
    factor, label : str
        Factor name and map label.
    x, y : ndarray
        Speed and torque breakpoints.
    values : ndarray (ny, nx)
        The map.
    unclamped : ndarray (ny, nx)
        The solution without bounds, gradient limits and monotonicity.
    clamped : list of dict
        Cells pulled back inside the factor bounds.
    residuals : ndarray
        Map value minus target at each operating point.
    """

    factor: str
    label: str
    x: np.ndarray
    y: np.ndarray
    values: np.ndarray
    unclamped: np.ndarray
    clamped: list[dict[str, Any]] = field(default_factory=list)
    residuals: np.ndarray = field(default_factory=lambda: np.zeros(0))


def fill_map(
    speed: Sequence[float],
    torque: Sequence[float],
    target: Sequence[float],
    x_bp: Sequence[float],
    y_bp: Sequence[float],
    *,
    bounds: tuple[float, float],
    smoothing: float = 1e-3,
    weights: Sequence[float] | None = None,
    gradient_limit: tuple[float | None, float | None] | None = None,
    monotonic: Mapping[str, int] | None = None,
    factor: str = "value",
    label: str = "MAP",
    prior: np.ndarray | None = None,
    prior_weight: float = 1e-2,
) -> MapFill:
    """Fill one map from target values at operating points.

    Parameters
    ----------
    speed, torque, target : sequence of float
        Operating points and the values wanted there.
    x_bp, y_bp : sequence of float
        Speed and torque breakpoints (strictly increasing, at least two each).
    bounds : (low, high)
        Factor bounds; the map is kept within them.
    smoothing : float
        Weight of the bending energy (dimensionless, see the module notes).
    weights : sequence of float, optional
        Weight of each operating point's fit (default 1).
    gradient_limit : (g_x, g_y), optional
        Maximum absolute slope per rpm and per Nm (``None`` for no limit on that axis).
    monotonic : mapping, optional
        ``{"x": +1 | -1, "y": +1 | -1}``: non-decreasing (+1) / non-increasing (-1) along
        that axis.
    prior : ndarray (len(y_bp), len(x_bp)), optional
        The map being replaced (e.g. the ECU's baseline at these breakpoints). The fill is
        then ``prior + delta``: the bending penalty acts on ``delta`` and a ridge of
        ``prior_weight`` pulls ``delta`` to zero, so the map follows the optimum at the
        operating points and returns smoothly to the prior away from them (cells that no
        operating point informs keep the prior's values). The bounds then cover the prior's
        range as well, so a prior value outside the DoE range is kept, not clamped.
    prior_weight : float
        Ridge weight on ``delta`` (dimensionless, per cell, in units of the factor range).
    """
    d = _fill_inputs((speed, torque, target), (x_bp, y_bp), bounds, weights, prior, label)
    A, rhs = _normal_system(d, smoothing, prior_weight)
    z_free = np.linalg.lstsq(A, rhs, rcond=None)[0]
    res = optimize.lsq_linear(A, rhs, bounds=(0.0, 1.0), method="bvls")
    z = res.x
    G, h = _shape_constraints(d.x, d.y, gradient_limit, monotonic, d.scale)
    if G.shape[0]:
        z = _shaped_solution(A, rhs, z, G, h, label=label, scale=d.scale)
    z = np.clip(z, 0.0, 1.0)
    ny, nx = d.y.size, d.x.size
    values = (d.lo + d.scale * z).reshape(ny, nx)
    unclamped = (d.lo + d.scale * z_free).reshape(ny, nx)
    clamped = _clamped_cells(d, values, unclamped, label=label, factor=factor)
    resid = interpolation_matrix(d.x, d.y, d.speed, d.torque) @ values.ravel() - d.target
    if clamped:
        log.info("%s: %d cell(s) clamped to the factor bounds", label, len(clamped))
    return MapFill(
        factor=factor,
        label=label,
        x=d.x,
        y=d.y,
        values=values,
        unclamped=unclamped,
        clamped=clamped,
        residuals=resid,
    )


@dataclass
class _FillInputs:
    """The checked inputs of one :func:`fill_map` (arrays of float, values in factor units)."""

    #: speed and torque breakpoints
    x: np.ndarray
    y: np.ndarray
    #: the operating points, the values wanted there and their weights
    speed: np.ndarray
    torque: np.ndarray
    target: np.ndarray
    weights: np.ndarray
    #: the bounds the map is kept in (the factor bounds, widened to the prior's range)
    lo: float
    hi: float
    prior: np.ndarray | None

    @property
    def scale(self) -> float:
        """The value range the solution is normalised by (``hi - lo``)."""
        return self.hi - self.lo


def _fill_inputs(
    points: tuple[Sequence[float], Sequence[float], Sequence[float]],
    axes: tuple[Sequence[float], Sequence[float]],
    bounds: tuple[float, float],
    weights: Sequence[float] | None,
    prior: np.ndarray | None,
    label: str,
) -> _FillInputs:
    """:func:`fill_map`'s arguments checked and as arrays; :class:`ConfigError` if unusable.

    ``points``: speed, torque and target values; ``axes``: speed and torque breakpoints.
    """
    x = np.asarray(axes[0], dtype=float)
    y = np.asarray(axes[1], dtype=float)
    for name, ax in (("speed_rpm", x), ("torque_nm", y)):
        if ax.size < 2 or np.any(np.diff(ax) <= 0):
            raise ConfigError(
                f"maps.{name}: breakpoints must be at least two strictly increasing values"
            )
    sp, tq, tv = (np.asarray(a, dtype=float).reshape(-1) for a in points)
    if not sp.size == tq.size == tv.size or sp.size == 0:
        raise ConfigError("fill_map: speed, torque and target need the same non-zero length")
    if not np.isfinite(np.r_[sp, tq, tv]).all():
        raise ConfigError("fill_map: NaN or infinite operating point or target value")
    lo, hi = float(bounds[0]), float(bounds[1])
    if not lo < hi:
        raise ConfigError(f"fill_map: empty bounds {bounds}")
    if prior is not None:
        prior = np.asarray(prior, dtype=float)
        if prior.shape != (y.size, x.size) or not np.isfinite(prior).all():
            raise ConfigError(
                f"fill_map: {label}: prior must be a finite "
                f"{y.size} x {x.size} array, got shape {prior.shape}"
            )
        lo, hi = min(lo, float(prior.min())), max(hi, float(prior.max()))
    w = np.ones(sp.size) if weights is None else np.asarray(weights, dtype=float)
    return _FillInputs(x, y, sp, tq, tv, w, lo, hi, prior)


def _normal_system(
    d: _FillInputs, smoothing: float, prior_weight: float
) -> tuple[np.ndarray, np.ndarray]:
    """``A``, ``rhs`` of the least-squares problem ``min |A z - rhs|^2`` on ``z`` in [0, 1].

    Rows: the weighted interpolation of the operating points, the bending energy (of the map,
    or of ``map - prior`` when there is a prior) and a ridge (tiny, towards the mean target;
    or ``prior_weight``, towards the prior).
    """
    scale = d.scale
    nx, ny = d.x.size, d.y.size
    w = d.weights
    B = interpolation_matrix(d.x, d.y, d.speed, d.torque) * np.sqrt(w)[:, None]
    b = (d.target - d.lo) / scale * np.sqrt(w)
    E = bending_matrix(d.x, d.y) * np.sqrt(max(smoothing, 0.0))
    if d.prior is None:
        # a tiny ridge towards the mean target keeps cells far from all data determined
        ridge = 1e-8
        mean_t = float(np.average((d.target - d.lo) / scale, weights=w if w.sum() > 0 else None))
        anchor = mean_t * np.ones(nx * ny)
        bend_rhs = np.zeros(E.shape[0])
    else:  # prior + delta: bend and shrink delta, not the map
        ridge = max(float(prior_weight), 1e-12)
        anchor = (d.prior.ravel() - d.lo) / scale
        bend_rhs = E @ anchor
    A = np.vstack([B, E, np.sqrt(ridge) * np.eye(nx * ny)])
    rhs = np.r_[b, bend_rhs, np.sqrt(ridge) * anchor]
    return A, rhs


def _shaped_solution(
    A: np.ndarray,
    rhs: np.ndarray,
    z: np.ndarray,
    G: np.ndarray,
    h: np.ndarray,
    *,
    label: str,
    scale: float,
) -> np.ndarray:
    """The least-squares solution on [0, 1] with ``G z <= h`` (SLSQP from ``z``).

    Raises :class:`OptimisationError` when the shape constraints cannot be met.
    """
    H = A.T @ A
    g0 = A.T @ rhs

    def fun(zz: np.ndarray) -> float:
        return float(0.5 * zz @ H @ zz - g0 @ zz)

    def jac(zz: np.ndarray) -> np.ndarray:
        return H @ zz - g0

    out = optimize.minimize(
        fun,
        np.clip(z, 0, 1),
        jac=jac,
        method="SLSQP",
        bounds=[(0.0, 1.0)] * z.size,
        constraints=[{"type": "ineq", "fun": lambda zz: h - G @ zz, "jac": lambda zz: -G}],
        options={"maxiter": 500, "ftol": 1e-12},
    )
    viol = float(np.max(G @ out.x - h, initial=0.0))
    if viol > 1e-6:
        raise OptimisationError(
            f"{label}: the gradient limits / monotonicity cannot be met within the "
            f"bounds (violation {viol * scale:.3g})",
            binding=[f"{label} shape"],
        )
    return out.x


def _clamped_cells(
    d: _FillInputs, values: np.ndarray, unclamped: np.ndarray, *, label: str, factor: str
) -> list[dict[str, Any]]:
    """The cells whose unconstrained solution lies outside ``d.lo .. d.hi`` (row-major)."""
    clamped = []
    tol = 1e-9 * d.scale
    for j in range(d.y.size):
        for i in range(d.x.size):
            u = unclamped[j, i]
            if u < d.lo - tol or u > d.hi + tol:
                clamped.append(
                    {
                        "label": label,
                        "factor": factor,
                        "row": j,
                        "col": i,
                        "speed_rpm": float(d.x[i]),
                        "torque_nm": float(d.y[j]),
                        "unclamped": float(u),
                        "value": float(values[j, i]),
                        "bound": "low" if u < d.lo else "high",
                    }
                )
    return clamped


def _shape_constraints(
    x: np.ndarray,
    y: np.ndarray,
    gradient_limit: tuple[float | None, float | None] | None,
    monotonic: Mapping[str, int] | None,
    scale: float,
) -> tuple[np.ndarray, np.ndarray]:
    nx, ny = x.size, y.size
    rows: list[np.ndarray] = []
    rhs: list[float] = []

    def diff_row(a: int, b: int) -> np.ndarray:
        r = np.zeros(nx * ny)
        r[b], r[a] = 1.0, -1.0
        return r

    pairs_x = [
        (j * nx + i, j * nx + i + 1, x[i + 1] - x[i]) for j in range(ny) for i in range(nx - 1)
    ]
    pairs_y = [
        (j * nx + i, (j + 1) * nx + i, y[j + 1] - y[j]) for j in range(ny - 1) for i in range(nx)
    ]
    gl = gradient_limit or (None, None)
    for pairs, g, axis in ((pairs_x, gl[0], "x"), (pairs_y, gl[1], "y")):
        if g is not None:
            if not g > 0:
                raise ConfigError(f"gradient limit along {axis} must be > 0, got {g}")
            for a, b, dist in pairs:
                r = diff_row(a, b)
                rows += [r, -r]
                rhs += [g * dist / scale] * 2
        sign = (monotonic or {}).get(axis)
        if sign is not None:
            if sign not in (1, -1):
                raise ConfigError(f"monotonic.{axis} must be +1 or -1, got {sign}")
            for a, b, _ in pairs:
                rows.append(-sign * diff_row(a, b))
                rhs.append(0.0)
    unknown = set(monotonic or {}) - {"x", "y"}
    if unknown:
        raise ConfigError(f"monotonic: unknown axis {sorted(unknown)}; use 'x' or 'y'")
    if not rows:
        return np.zeros((0, nx * ny)), np.zeros(0)
    return np.asarray(rows), np.asarray(rhs)


def default_breakpoints(values: Sequence[float], n: int = 6) -> list[float]:
    """Evenly spaced breakpoints spanning ``values`` (used when ``[maps]`` gives none)."""
    v = np.asarray(values, dtype=float)
    lo, hi = float(v.min()), float(v.max())
    if hi <= lo:
        hi = lo + 1.0
    return [float(round(b, 6)) for b in np.linspace(lo, hi, n)]


def fill_maps(
    settings: pd.DataFrame,
    factors: Mapping[str, tuple[float, float]],
    *,
    speed_bp: Sequence[float] = (),
    torque_bp: Sequence[float] = (),
    labels: Mapping[str, str] | None = None,
    smoothing: float = 1e-3,
    weights: Sequence[float] | None = None,
    gradient_limits: Mapping[str, tuple[float | None, float | None]] | None = None,
    monotonic: Mapping[str, Mapping[str, int]] | None = None,
    priors: Mapping[str, np.ndarray] | None = None,
    prior_weight: float = 1e-2,
) -> list[MapFill]:
    """Fill one map per factor from a frame of optimum settings per operating point.

    Parameters
    ----------
    settings : DataFrame
        Columns ``speed_rpm``, ``torque_nm`` and one per factor.
    factors : mapping
        ``{factor: (low, high)}`` bounds, in map order.
    speed_bp, torque_bp : sequence of float
        Breakpoints (default: 6 evenly spaced over the operating points).
    labels : mapping, optional
        Label name per factor (default :data:`DEFAULT_LABELS`, else ``<FACTOR>_KF``).
    gradient_limits, monotonic : mapping, optional
        Per factor, see :func:`fill_map`.
    priors : mapping, optional
        Per factor, the map being replaced at these breakpoints (see :func:`fill_map`).
    """
    missing = [c for c in ("speed_rpm", "torque_nm", *factors) if c not in settings.columns]
    if missing:
        raise ConfigError(f"settings lack column(s): {', '.join(missing)}")
    xs = list(speed_bp) or default_breakpoints(settings["speed_rpm"])
    ys = list(torque_bp) or default_breakpoints(settings["torque_nm"])
    labels = dict(labels or {})
    out = []
    for f, (lo, hi) in factors.items():
        label = labels.get(f) or DEFAULT_LABELS.get(f) or f"{f.upper()}_KF"
        out.append(
            fill_map(
                settings["speed_rpm"],
                settings["torque_nm"],
                settings[f],
                xs,
                ys,
                bounds=(lo, hi),
                smoothing=smoothing,
                weights=weights,
                gradient_limit=(gradient_limits or {}).get(f),
                monotonic=(monotonic or {}).get(f),
                factor=f,
                label=label,
                prior=(priors or {}).get(f),
                prior_weight=prior_weight,
            )
        )
    return out


def baseline_priors(
    model: str, factors: Sequence[str], speed_bp: Sequence[float], torque_bp: Sequence[float]
) -> dict[str, np.ndarray]:
    """The plant ECU's shipped baseline maps of ``factors`` sampled at the breakpoints.

    Factors without a baseline map are left out.
    """
    from plant.ecu.ecu import baseline_calibration
    from plant.ecu.labels import FACTOR_MAPS

    base = baseline_calibration(model)
    out: dict[str, np.ndarray] = {}
    for f in factors:
        label = FACTOR_MAPS.get(f)
        if label is None or f == "fuel_mg":
            continue
        m = getattr(base, label)
        out[f] = np.array([[m(xv, yv) for xv in speed_bp] for yv in torque_bp])
    return out


def to_calibration(fills: Sequence[MapFill], *, provenance: Mapping[str, str] | None = None) -> Any:
    """Build a :class:`plant.ecu.caldata.CalibrationData` from filled maps.

    Labels known to the plant ECU (:data:`plant.ecu.labels.SPEC`) get its unit, long name
    and function; others the factor's signal unit.
    """
    from plant.ecu.caldata import Axis, CalibrationData, Label
    from plant.ecu.labels import SPEC
    from plant.signals import BY_NAME

    cal = CalibrationData(provenance=dict(provenance or {}))
    for fm in fills:
        spec = SPEC.get(fm.label)
        unit = spec.unit if spec else (BY_NAME[fm.factor].unit if fm.factor in BY_NAME else "")
        long_name = spec.long_name if spec else f"{fm.factor} over engine speed and torque"
        function = spec.function if spec else "Calibration"
        if function not in cal.functions:
            cal.add_function(function, "1.0", f"{function} (model-based calibration)")
        cal.add(
            Label(
                fm.label,
                "map",
                np.asarray(fm.values, dtype=float),
                x=Axis(fm.x, "rpm", "speed_rpm"),
                y=Axis(fm.y, "Nm", "torque_nm"),
                unit=unit,
                long_name=long_name,
                function=function,
            )
        )
    return cal
