"""Transient DoE on the two-shaft gas turbine: governor gains from a scripted load manoeuvre.

Factors: the PT-speed governor's ``Kp`` and ``Ki`` (the reference's 40 / 30 in the middle of
the range). Test per point: the reference's load-steps manoeuvre (MIL, the reference set with
its one-tick I/O delay) at one sampling time. Responses from the trace: settling time after
the +25 % step, the N_PT dip and the overshoot after the -50 % drop, the fuel oscillation A_F
after the step, the margin of N_PT to its 1.07 limit. Quadratic response surfaces
(:class:`calibrate.models.poly.PolynomialSurrogate`), then the gain pair with the shortest
predicted settling time whose predicted A_F and overshoot stay under their limits, checked by
one more run and exported as calibration labels (``GT_Gov_Kp``, ``GT_Gov_Ki``).

The point runs are in process (the plant's kernel at 1 ms, the controller in Python); the
bench's transient-DoE path over the plant link is the plant-interface issue's and not used.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from plans.designs import Region, make_design
from plans.factors import Factor, FactorSpace
from plant.ecu.caldata import CalibrationData
from plant.errors import ConfigError, OptimisationError
from plant.gasturbine.controller import GtControllerSettings
from plant.gasturbine.experiments import LOAD_STEPS, load_step_figures, run_loop

log = logging.getLogger(__name__)

FACTORS = (Factor("gov_kp", 20.0, 60.0, "kg/s"), Factor("gov_ki", 10.0, 40.0, "kg/s2"))
#: response name -> (figure key, transform of the figure)
RESPONSES = ("settling_s", "npt_dip_pct", "overshoot_pct", "af_pct", "npt_margin_pct")


@dataclass(frozen=True)
class GainDoeResult:
    """Design with its measured responses, the chosen gains and their check run."""

    table: pd.DataFrame
    best: dict[str, float]
    predicted: dict[str, float]
    measured: dict[str, float]
    limits: dict[str, float]
    calibration: CalibrationData


def responses(kp: float, ki: float, sampling_ms: int) -> dict[str, float]:
    """Run the manoeuvre with these gains and read the responses from its trace."""
    cs = GtControllerSettings(period_s=sampling_ms / 1000.0, kp=kp, ki=ki)
    f = load_step_figures(run_loop(LOAD_STEPS, settings=cs), LOAD_STEPS)
    return {
        "settling_s": f["settling_1_s"],
        "npt_dip_pct": 100.0 * (1.0 - f["npt_min_step1"]),
        "overshoot_pct": 100.0 * (f["npt_max_drop"] - 1.0),
        "af_pct": f["af_step1_pct"],
        "npt_margin_pct": 100.0 * (1.07 - f["npt_max_drop"]),
    }


def run_gain_doe(
    *,
    n_points: int = 16,
    sampling_ms: int = 75,
    af_max_pct: float = 6.0,
    overshoot_max_pct: float = 5.6,
    seed: int = 0,
) -> GainDoeResult:
    """The whole transient DoE: design, runs, models, constrained optimum, check, labels.

    Raises
    ------
    ConfigError
        Too few points for a quadratic model in two factors (6 terms; at least 8 points).
    OptimisationError
        No gain pair meets the limits on the models.
    """
    from calibrate.models.poly import PolynomialSurrogate

    if n_points < 8:
        raise ConfigError(f"gain DoE: n_points {n_points} < 8 (quadratic in 2 factors)")
    region = Region(FactorSpace(FACTORS))
    design = make_design(region, "lhs_maximin", n_points, seed=seed)
    table = region.physical(design.coded)[[f.name for f in FACTORS]].copy()
    rows = []
    for kp, ki in table.itertuples(index=False):
        rows.append(responses(float(kp), float(ki), sampling_ms))
        log.info("gains %.1f / %.1f -> %s", kp, ki, rows[-1])
    table = pd.concat([table.reset_index(drop=True), pd.DataFrame(rows)], axis=1)
    x = table[["gov_kp", "gov_ki"]].to_numpy()
    bounds = [(f.low, f.high) for f in FACTORS]
    models = {
        r: PolynomialSurrogate(order=2, bounds=bounds).fit(x, table[r].to_numpy())
        for r in ("settling_s", "af_pct", "overshoot_pct")
    }
    g = np.stack(np.meshgrid(np.linspace(20.0, 60.0, 81), np.linspace(10.0, 40.0, 61)), -1).reshape(
        -1, 2
    )
    pred = {r: np.asarray(mdl.predict(g)).ravel() for r, mdl in models.items()}
    ok = (pred["af_pct"] <= af_max_pct) & (pred["overshoot_pct"] <= overshoot_max_pct)
    if not ok.any():
        raise OptimisationError(
            f"gain DoE: no gains meet A_F <= {af_max_pct} % and overshoot <= "
            f"{overshoot_max_pct} % on the models"
        )
    i = int(np.flatnonzero(ok)[np.argmin(pred["settling_s"][ok])])
    best = {"gov_kp": float(g[i, 0]), "gov_ki": float(g[i, 1])}
    predicted = {r: float(v[i]) for r, v in pred.items()}
    measured = responses(best["gov_kp"], best["gov_ki"], sampling_ms)
    cal = CalibrationData(
        provenance={"tool": "calibrate.turbine_doe", "plant": "gt-2shaft", "seed": str(seed)}
    )
    cal.add(
        CalibrationData.value_label(
            "GT_Gov_Kp", best["gov_kp"], "kg/s", long_name="PT governor gain, per unit N_PT"
        )
    )
    cal.add(
        CalibrationData.value_label(
            "GT_Gov_Ki", best["gov_ki"], "kg/s2", long_name="PT governor integral gain"
        )
    )
    cal.add(
        CalibrationData.value_label(
            "GT_Ctl_Ts", float(sampling_ms), "ms", long_name="controller sampling time"
        )
    )
    limits = {"af_max_pct": af_max_pct, "overshoot_max_pct": overshoot_max_pct}
    return GainDoeResult(table, best, predicted, measured, limits, cal)


def export(result: GainDoeResult, path: str | Path) -> Path:
    """Write the chosen gains as a calibration file (format from the suffix)."""
    from plant.ecu.formats import dump_file

    return dump_file(result.calibration, path)
