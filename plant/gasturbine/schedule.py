"""VIGV schedule over corrected gas-generator speed (reference §1.3, numbers ASSUMED there)."""

from __future__ import annotations

import itertools

#: (corrected N_GG / N_GG,d, VIGV deg) breakpoints: closed -35 deg up to 0.80, open at 0.97.
VIGV_POINTS = ((0.80, -35.0), (0.97, 0.0))


def vigv_schedule(n_cor: float, points: tuple[tuple[float, float], ...] = VIGV_POINTS) -> float:
    """VIGV angle (deg) at corrected relative gas-generator speed ``n_cor``; held outside."""
    (x0, y0), (x1, y1) = points[0], points[-1]
    if n_cor <= x0:
        return y0
    if n_cor >= x1:
        return y1
    for (xa, ya), (xb, yb) in itertools.pairwise(points):
        if xa <= n_cor <= xb:
            return ya + (yb - ya) * (n_cor - xa) / (xb - xa)
    return y1
