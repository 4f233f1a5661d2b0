"""Design quality metrics, reported with every plan.

* ``d_efficiency`` -- ``det(F'F / n)^(1/p)`` of the model matrix F in coded units (1 for an
  orthogonal two-level design of a linear model; 0 when the model cannot be estimated);
* ``condition_number`` -- 2-norm condition number of F (None when singular);
* ``min_distance`` -- smallest pairwise Euclidean distance between distinct points in coded
  units (-1..+1); ``replicates`` counts repeated points (centre points, optimal replicates);
* ``cl2_discrepancy`` -- centered L2 discrepancy of the design mapped to the unit cube;
* ``points_per_parameter`` -- n / p;
* ``n_points`` and ``n_parameters``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.stats import qmc

from plans.optimal import min_distance, model_matrix, model_terms


def quality(
    coded: np.ndarray, *, order: int = 2, max_degree: Sequence[int | None] | None = None
) -> dict[str, float | int | None]:
    """Quality metrics of a coded design (rows = points, columns = variables in -1..+1).

    Parameters
    ----------
    coded : ndarray (n, k)
        The design in coded units.
    order : int
        Total degree of the polynomial model the metrics refer to.
    max_degree : sequence, optional
        Per variable the highest power supported (see :func:`plans.optimal.model_terms`).

    Returns
    -------
    dict
        ``n_points, n_parameters, points_per_parameter, d_efficiency, condition_number,
        replicates, min_distance, cl2_discrepancy`` (floats, None where undefined).
    """
    x = np.asarray(coded, dtype=float)
    n, k = x.shape
    terms = model_terms(k, order, max_degree)
    p = len(terms)
    out: dict[str, float | int | None] = {
        "n_points": int(n),
        "n_parameters": int(p),
        "points_per_parameter": round(n / p, 4),
    }
    d_eff, cond = 0.0, None
    if n >= p:
        f = model_matrix(x, terms)
        sign, logdet = np.linalg.slogdet(f.T @ f / n)
        sv = np.linalg.svd(f, compute_uv=False)
        if sign > 0 and sv[-1] > 1e-12 * sv[0]:
            d_eff = float(math.exp(logdet / p))
            cond = float(sv[0] / sv[-1])
    out["d_efficiency"] = round(d_eff, 6)
    out["condition_number"] = None if cond is None else round(cond, 4)
    distinct = np.unique(np.round(x, 9), axis=0)
    out["replicates"] = int(n - len(distinct))
    md = min_distance(distinct)
    out["min_distance"] = None if not math.isfinite(md) else round(md, 6)
    if n >= 1:
        u = np.clip((x + 1.0) / 2.0, 0.0, 1.0)
        out["cl2_discrepancy"] = round(float(qmc.discrepancy(u, method="CD")), 8)
    else:
        out["cl2_discrepancy"] = None
    return out


def summarise(per_group: Sequence[dict]) -> dict[str, float | int | None]:
    """Summary over groups (operating points): worst case of each metric, total points."""
    if not per_group:
        return {}
    out: dict[str, float | int | None] = {"n_points": int(sum(g["n_points"] for g in per_group))}
    out["n_parameters"] = per_group[0]["n_parameters"]
    out["replicates"] = int(sum(g.get("replicates", 0) for g in per_group))
    worst = {
        "points_per_parameter": min,
        "d_efficiency": min,
        "condition_number": max,
        "min_distance": min,
        "cl2_discrepancy": max,
    }
    for key, fn in worst.items():
        vals = [g[key] for g in per_group if g.get(key) is not None]
        if key == "condition_number" and any(g.get(key) is None for g in per_group):
            out[key] = None
        else:
            out[key] = fn(vals) if vals else None
    return out
