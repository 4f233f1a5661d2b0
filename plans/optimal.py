"""Polynomial model matrices, D-/I-optimal exchange and maximin selection (coded units).

All functions work on coded designs (every variable in -1..+1) and are vectorised with numpy:
one exchange step evaluates every (design point, candidate) swap at once through the
rank-two update formulas of the information matrix.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from plant.errors import PlanError

log = logging.getLogger(__name__)


def model_terms(k: int, order: int, max_degree: Sequence[int | None] | None = None) -> np.ndarray:
    """Exponent table of a full polynomial of total degree ``order`` in ``k`` variables.

    Parameters
    ----------
    k : int
        Number of variables.
    order : int
        Total degree (1 linear, 2 quadratic with two-factor interactions, 3 cubic...).
    max_degree : sequence of int or None, optional
        Per variable, the highest power it can carry (a discrete factor with L levels
        supports powers up to L - 1); None = unlimited.

    Returns
    -------
    ndarray of int, shape (p, k)
        One row per model term, the intercept first, ordered by total degree.
    """
    if order < 1:
        raise PlanError(f"model order must be >= 1, got {order}")
    caps = [order if m is None else min(order, int(m)) for m in (max_degree or [None] * k)]
    terms = [e for e in itertools.product(*(range(c + 1) for c in caps)) if sum(e) <= order]
    terms.sort(key=lambda e: (sum(e), tuple(-x for x in e)))
    return np.array(terms, dtype=int).reshape(-1, k)


def model_matrix(coded: np.ndarray, terms: np.ndarray) -> np.ndarray:
    """Model matrix F (n, p): each column the product of the variables' powers of a term."""
    x = np.asarray(coded, dtype=float)
    top = int(terms.max()) if terms.size else 0
    powers = np.ones((top + 1, *x.shape))
    for d in range(1, top + 1):
        powers[d] = powers[d - 1] * x
    k = x.shape[1]
    f = np.ones((x.shape[0], terms.shape[0]))
    for j in range(k):
        f *= powers[terms[:, j], :, j].T
    return f


@dataclass
class ExchangeResult:
    """Outcome of :func:`exchange`: chosen candidate rows and the criterion reached."""

    indices: np.ndarray
    criterion: float
    iterations: int


def _inv(m: np.ndarray) -> np.ndarray:
    return np.linalg.inv(m)


def _quad(f: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Row-wise quadratic forms ``f_i' a f_i``."""
    return np.sum((f @ a) * f, axis=1)


def _greedy_start(
    fc: np.ndarray, n: int, m0: np.ndarray, rng: np.random.Generator, jitter: bool
) -> np.ndarray:
    """Sequential D-optimal start: add the candidate of largest prediction variance."""
    p = fc.shape[1]
    ridge = 1e-6 * max(1.0, float(np.trace(m0)) / p) * np.eye(p)
    a = _inv(m0 + ridge + 1e-8 * np.eye(p))
    d = _quad(fc, a)
    chosen = np.empty(n, dtype=int)
    for t in range(n):
        if jitter:
            top = np.argpartition(-d, min(4, len(d) - 1))[:5]
            j = int(rng.choice(top))
        else:
            j = int(np.argmax(d))
        chosen[t] = j
        v = a @ fc[j]
        denom = 1.0 + fc[j] @ v
        a = a - np.outer(v, v) / denom
        d = d - (fc @ v) ** 2 / denom
    return chosen


def exchange(
    fc: np.ndarray,
    n: int,
    *,
    criterion: str = "D",
    fixed: np.ndarray | None = None,
    moments: np.ndarray | None = None,
    starts: int = 2,
    max_iter: int = 500,
    replicates: bool = True,
    seed: int | np.random.Generator = 0,
) -> ExchangeResult:
    """Select ``n`` rows of a candidate model matrix by Fedorov exchange.

    Parameters
    ----------
    fc : ndarray (N, p)
        Model matrix of the candidates.
    n : int
        Number of points to select.
    criterion : {"D", "I"}
        D: maximise ``log det(F'F)``; I: minimise the average prediction variance
        ``trace((F'F)^-1 W)`` over the region described by ``moments``.
    fixed : ndarray (m, p), optional
        Model-matrix rows already in the design (kept; augmentation).
    moments : ndarray (p, p), optional
        Region moment matrix ``W`` for I-optimality (default: mean of ``f f'`` over ``fc``).
    starts : int
        Independent starts (greedy sequential start, randomised after the first).
    max_iter : int
        Exchange steps per start.
    replicates : bool
        Allow a candidate to be chosen more than once.
    seed : int or Generator
        Randomness of the starts.

    Raises
    ------
    PlanError
        Too few points for the model (the minimum is stated) or a singular design.
    """
    fc = np.asarray(fc, dtype=float)
    big_n, p = fc.shape
    crit = criterion.upper()
    if crit not in ("D", "I"):
        raise PlanError(f"unknown optimality criterion {criterion!r}; valid: D, I")
    m_fixed = np.zeros((p, p)) if fixed is None or len(fixed) == 0 else fixed.T @ fixed
    n_fixed = 0 if fixed is None else len(fixed)
    if n + n_fixed < p:
        raise PlanError(
            f"{n + n_fixed} points cannot support a model with {p} parameters: "
            f"at least {p} points are needed"
        )
    if not replicates and n > big_n:
        raise PlanError(f"{n} distinct points requested from only {big_n} candidates")
    w = moments if moments is not None else (fc.T @ fc) / big_n
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    best: ExchangeResult | None = None
    for s in range(max(1, starts)):
        idx = _greedy_start(fc, n, m_fixed, rng, jitter=s > 0)
        if not replicates:
            idx = _dedupe_start(idx, big_n, rng)
        m = m_fixed + fc[idx].T @ fc[idx]
        if np.linalg.matrix_rank(m) < p:
            raise PlanError(
                f"the candidate set cannot support the {p}-parameter model "
                "(singular information matrix); lower the model order or relax "
                "the constraints"
            )
        it = 0
        for it in range(1, max_iter + 1):  # noqa: B007 - reported
            a = _inv(m)
            fa = fc @ a
            d_jj = np.sum(fa * fc, axis=1)
            fd = fc[idx]
            d_ij = fd @ fa.T
            d_ii = _quad(fd, a)
            if crit == "D":
                gain = (1.0 + d_jj[None, :]) * (1.0 - d_ii[:, None]) + d_ij**2 - 1.0
            else:
                b = a @ w @ a
                fb = fc @ b
                b_jj = np.sum(fb * fc, axis=1)
                b_ij = fd @ fb.T
                b_ii = _quad(fd, b)
                a_j = 1.0 + d_jj[None, :]
                c = d_ij / a_j
                denom = 1.0 - d_ii[:, None] + d_ij**2 / a_j
                with np.errstate(divide="ignore", invalid="ignore"):
                    delta = (
                        -b_jj[None, :] / a_j
                        + (b_ii[:, None] - 2 * c * b_ij + c**2 * b_jj[None, :]) / denom
                    )
                delta = np.where(denom > 1e-10, delta, np.inf)
                gain = -delta / max(float(np.trace(a @ w)), 1e-300)
            if not replicates:
                gain[:, idx] = -np.inf
            gain[np.arange(n), idx] = -np.inf
            flat = int(np.argmax(gain))
            i, j = divmod(flat, big_n)
            if not gain[i, j] > 1e-9:
                break
            m = m + np.outer(fc[j], fc[j]) - np.outer(fc[idx[i]], fc[idx[i]])
            idx = idx.copy()
            idx[i] = j
        value = (
            float(np.linalg.slogdet(m)[1])
            if crit == "D"
            else float(np.trace(np.linalg.solve(m, w)))
        )
        better = best is None or (value > best.criterion if crit == "D" else value < best.criterion)
        if better:
            best = ExchangeResult(indices=idx, criterion=value, iterations=it)
    return best  # type: ignore[return-value]


def _dedupe_start(idx: np.ndarray, big_n: int, rng: np.random.Generator) -> np.ndarray:
    seen: set[int] = set()
    out = idx.copy()
    free = [j for j in rng.permutation(big_n).tolist() if j not in set(idx.tolist())]
    for t, j in enumerate(idx.tolist()):
        if j in seen:
            out[t] = free.pop()
        seen.add(int(out[t]))
    return out


def sq_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared Euclidean distances between the rows of ``a`` (m, k) and ``b`` (n, k)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    d = np.sum(a * a, axis=1)[:, None] + np.sum(b * b, axis=1)[None, :] - 2.0 * (a @ b.T)
    return np.maximum(d, 0.0)


def min_dist_to(a: np.ndarray, b: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """For every row of ``a``: distance to the nearest row of ``b`` (inf when ``b`` is
    empty)."""
    a = np.asarray(a, dtype=float)
    if len(b) == 0:
        return np.full(len(a), np.inf)
    out = np.empty(len(a))
    for s in range(0, len(a), chunk):
        out[s : s + chunk] = np.sqrt(sq_dist(a[s : s + chunk], b).min(axis=1))
    return out


def min_distance(x: np.ndarray) -> float:
    """Smallest pairwise Euclidean distance of the rows of ``x`` (inf with < 2 rows)."""
    x = np.asarray(x, dtype=float)
    if len(x) < 2:
        return float("inf")
    d2 = np.sum((x[:, None, :] - x[None, :, :]) ** 2, axis=2)
    d2[np.diag_indices(len(x))] = np.inf
    return float(np.sqrt(d2.min()))


def maximin_select(
    cand: np.ndarray,
    n: int,
    *,
    fixed: np.ndarray | None = None,
    max_iter: int = 1000,
    seed: int | np.random.Generator = 0,
) -> np.ndarray:
    """Choose ``n`` candidate rows that maximise the minimum distance (to each other and to
    ``fixed``): greedy farthest-point start, then exchange of the closest pair's points.

    Returns
    -------
    ndarray of int
        Indices into ``cand``.
    """
    cand = np.asarray(cand, dtype=float)
    big_n = len(cand)
    if n > big_n:
        raise PlanError(f"{n} points requested but only {big_n} feasible candidates exist")
    if n == 0:
        return np.zeros(0, dtype=int)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    fixed = np.zeros((0, cand.shape[1])) if fixed is None else np.asarray(fixed, dtype=float)
    if len(fixed):
        dmin = min_dist_to(cand, fixed)
        first = int(np.argmax(dmin))
    else:
        first = int(rng.integers(big_n))
        dmin = np.full(big_n, np.inf)
    chosen = [first]
    dmin = np.minimum(dmin, np.sqrt(np.sum((cand - cand[first]) ** 2, axis=1)))
    for _ in range(1, n):
        j = int(np.argmax(dmin))
        chosen.append(j)
        dmin = np.minimum(dmin, np.sqrt(np.sum((cand - cand[j]) ** 2, axis=1)))
    idx = np.array(chosen, dtype=int)
    # exchange refinement
    dc = np.sqrt(sq_dist(cand, cand[idx]))  # (N, n)
    df = min_dist_to(cand, fixed)
    for _ in range(max_iter):
        sub = dc[idx]  # (n, n) distances among chosen
        sub = sub.copy()
        sub[np.diag_indices(n)] = np.inf
        nn = np.minimum(sub.min(axis=1), df[idx])
        worst = np.flatnonzero(nn <= nn.min() + 1e-12)
        improved = False
        for i in worst:
            mask = np.ones(n, dtype=bool)
            mask[i] = False
            others = dc[:, mask].min(axis=1) if n > 1 else np.full(big_n, np.inf)
            score = np.minimum(others, df)
            score[idx] = -np.inf
            j = int(np.argmax(score))
            if score[j] > nn[i] + 1e-12:
                idx[i] = j
                dc[:, i] = np.sqrt(np.sum((cand - cand[j]) ** 2, axis=1))
                improved = True
                break
        if not improved:
            break
    return idx


def _inv_pow(d2: np.ndarray, scale: float, h: int) -> np.ndarray:
    """``(scale / d2) ** h`` by repeated squaring (much faster than a float power)."""
    base = scale / np.maximum(d2, 1e-300)
    out = None
    while h:
        if h & 1:
            out = base if out is None else out * base
        h >>= 1
        if h:
            base = base * base
    return out


def optimise_lhs(
    x0: np.ndarray,
    *,
    iterations: int | None = None,
    p: float = 32.0,
    partners: int | None = None,
    seed: int | np.random.Generator = 0,
) -> np.ndarray:
    """Improve a Latin hypercube (values in 0..1) for maximin by within-column swaps.

    Minimises the Morris-Mitchell criterion ``phi_p = sum(d_ij^-p)``: each step takes a point
    of the closest pair and evaluates at once every swap of one of its coordinates with the
    same coordinate of another point (up to ``partners`` random other points, every column);
    a swap keeps the Latin hypercube property. The best improving swap is made; when none
    improves, random points are tried, and the search stops after ``n`` failures in a row.

    Parameters
    ----------
    x0 : ndarray (n, k)
        Latin hypercube in 0..1.
    iterations : int, optional
        Maximum number of steps (default ``min(max(200, 8 n), 3000)``; the min distance
        of a 40-point design levels off after about 200-300 steps).
    p : float
        Exponent of the Morris-Mitchell criterion (large: close to pure maximin), rounded to
        an even integer.
    partners : int, optional
        Swap partners evaluated per step (default: every other point up to 40 points, then
        ``max(12, 1600 // n)`` random ones).
    seed : int or Generator
        Randomness (partners, restarts).
    """
    x = np.array(x0, dtype=float, copy=True)
    n = x.shape[0]
    if n < 3:
        return x
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    iterations = iterations if iterations is not None else min(max(200, 8 * n), 3000)
    d2 = sq_dist(x, x)
    d2[np.diag_indices(n)] = np.inf
    h = max(1, round(p / 2.0))  # integer power of the squared distance
    if partners is None:
        partners = n - 1 if n <= 41 else max(12, 1600 // n)
    s_n = max(1, min(n - 1, partners))
    stale = 0
    ar = np.arange(s_n)
    for _ in range(iterations):
        ci, cj = divmod(int(np.argmin(d2)), n)
        scale = d2[ci, cj]
        rows = [ci, cj] if stale == 0 else [int(rng.integers(n))]
        done = False
        for a in rows:
            if s_n == n - 1:
                bb = np.r_[0:a, a + 1 : n]
            else:
                bb = rng.choice(n - 1, s_n, replace=False)
                bb = bb + (bb >= a)
            xt = x.T  # (k, n)
            sq = (x[bb].T[:, :, None] - xt[:, None, :]) ** 2  # (k, s, n): (x_bc - x_mc)^2
            da = (x[a][:, None] - xt) ** 2  # (k, n)
            new_a = d2[a][None, None, :] - da[:, None, :] + sq
            new_b = d2[bb][None, :, :] - sq + da[:, None, :]
            new_a[:, :, a] = np.inf
            new_b[:, :, a] = np.inf
            new_a[:, ar, bb] = np.inf
            new_b[:, ar, bb] = np.inf
            with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
                t_new = (_inv_pow(new_a, scale, h) + _inv_pow(new_b, scale, h)).sum(axis=2)
                old_a = _inv_pow(d2[a], scale, h)  # (n,), 0 at m = a
                old_b = _inv_pow(d2[bb], scale, h)  # (s, n), 0 at m = b
            old_b[:, a] = 0.0
            t_old = old_a.sum() - old_a[bb] + old_b.sum(axis=1)  # (s,)
            gain = t_old[None, :] - t_new
            gain[~np.isfinite(gain)] = -np.inf
            c, j = divmod(int(np.argmax(gain)), s_n)
            if gain[c, j] > 1e-12 * max(1.0, float(t_old[j])):
                b = int(bb[j])
                x[a, c], x[b, c] = x[b, c], x[a, c]
                for r in (a, b):
                    row = np.sum((x - x[r]) ** 2, axis=1)
                    row[r] = np.inf
                    d2[r], d2[:, r] = row, row
                done = True
                break
        stale = 0 if done else stale + 1
        if stale > n:
            break
    return x
