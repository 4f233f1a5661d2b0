"""The per-point problems a campaign makes (:func:`build_problems`) and the validation loop's
bookkeeping: constraints at an operating point, limit back-off, measured rows appended."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from calibrate import campaign as cmp
from calibrate.optimise.campaign import _Backoff, _violations, _with_measurements, build_problems
from plant.errors import ConfigError, OptimisationError

CAMP = """
[campaign]
name = "problems"
seed = 1
[factors.soi_deg]
low = 0.0
high = 10.0
[factors.egr_pct]
low = 0.0
high = 50.0
[[operating_points]]
speed_rpm = 1000.0
torque_nm = 50.0
[responses]
signals = ["fuel_kg_h", "nox_g_h"]
[optimisation]
objective = "fuel_kg_h"
constraints = { nox_g_h = { max = 20.0 } }
budget = { nox_g_h = 10.0 }
"""


def table(name: str, factor: str, over: str, breakpoints: str, **curve: str) -> str:
    """A ``kind = "table"`` constraint; ``curve``: ``low`` and / or ``high`` as TOML arrays."""
    lines = [f'name = "{name}"', f'factor = "{factor}"', f'over = "{over}"']
    lines += [f"breakpoints = {breakpoints}", *(f"{k} = {v}" for k, v in curve.items())]
    return '[[constraints]]\nkind = "table"\n' + "\n".join(lines) + "\n"


LINEAR = """
[[constraints]]
name = "soi_torque"
coefficients = { soi_deg = 1.0, torque_nm = 0.02 }
upper = 8.0
[[constraints]]
name = "speed_window"
coefficients = { speed_rpm = 1.0 }
lower = 900.0
"""
CONSTRAINTS = (
    LINEAR
    + table("egr_over_torque", "egr_pct", "torque_nm", "[0.0, 200.0]", high="[40.0, 20.0]")
    + table("soi_over_egr", "soi_deg", "egr_pct", "[0.0, 50.0]", low="[1.0, 6.0]")
)


def fitted_at(*points: tuple[float, float], responses=("fuel_kg_h", "nox_g_h")):
    ops = pd.DataFrame(
        [
            {"op_id": i, "speed_rpm": s, "torque_nm": t, "weight": 1.0}
            for i, (s, t) in enumerate(points)
        ]
    )
    return SimpleNamespace(
        factors=["soi_deg", "egr_pct"],
        responses=dict.fromkeys(responses),
        operating_points=ops,
        hulls=None,
        feasibility=None,
        point_predictor=lambda op, names: (op, tuple(names)),
    )


def test_constraints_at_a_point_become_bounds_rows_and_boundaries():
    camp = cmp.loads(CAMP + CONSTRAINTS)
    (p,) = build_problems(fitted_at((2000.0, 100.0)), camp)
    # the table over torque caps EGR at 30 % at 100 Nm; soi keeps its range
    np.testing.assert_allclose(p.lower, [0.0, 0.0])
    np.testing.assert_allclose(p.upper, [10.0, 30.0])
    # soi + 0.02 * torque <= 8 at 100 Nm: soi <= 6; the speed-only constraint adds no row
    (row,) = p.linear
    assert row.name == "soi_torque"
    np.testing.assert_allclose(row.A, [[1.0, 0.0]])
    np.testing.assert_allclose(row.b, [6.0])
    # soi >= 1 + 0.1 * egr between the factors: >= 0 inside, < 0 outside
    g = p.boundaries["soi_over_egr"]
    np.testing.assert_allclose(g(np.array([[5.0, 20.0], [2.0, 20.0]])), [2.0, -1.0])
    assert p.limits == {"nox_g_h": (None, 20.0)}
    assert p.predict == (0, ("fuel_kg_h", "nox_g_h"))


def test_a_constraint_on_speed_alone_excludes_the_point_by_name():
    camp = cmp.loads(CAMP + CONSTRAINTS)
    with pytest.raises(OptimisationError, match=r"op 0 \(800 rpm, 20 Nm\).*speed_window") as ei:
        build_problems(fitted_at((800.0, 20.0)), camp)
    assert ei.value.binding == ["speed_window"]


def test_a_table_leaving_no_range_names_the_factor():
    text = CONSTRAINTS.replace("high = [40.0, 20.0]", "high = [40.0, -20.0]")
    with pytest.raises(OptimisationError, match="no range for egr_pct"):
        build_problems(fitted_at((2000.0, 190.0)), cmp.loads(CAMP + text))


def test_backoff_tightens_that_points_limits_only():
    camp = cmp.loads(CAMP)
    p0, p1 = build_problems(
        fitted_at((1000.0, 50.0), (2000.0, 80.0)), camp, backoff={1: {"nox_g_h": 1.5}}
    )
    assert p0.limits == {"nox_g_h": (None, 20.0)}
    assert p1.limits == {"nox_g_h": (None, 18.5)}


def test_a_response_without_a_model_is_a_config_error():
    with pytest.raises(ConfigError, match=r"needs model.*nox_g_h"):
        build_problems(fitted_at((1000.0, 50.0), responses=("fuel_kg_h",)), cmp.loads(CAMP))


def test_backoff_accumulates_the_excess_plus_a_fifth_percent_of_the_limit():
    camp = cmp.loads(CAMP)
    back = _Backoff()
    back.add(camp, {3: {"nox_g_h": 1.0}}, {"nox_g_h": 0.5})
    back.add(camp, {3: {"nox_g_h": 2.0}}, {})
    assert back.points == {3: {"nox_g_h": pytest.approx(3.0 + 2 * 0.002 * 20.0)}}
    assert back.budgets == {"nox_g_h": pytest.approx(0.5 + 0.002 * 10.0)}


def test_measured_rows_are_numbered_on_from_the_last_point_id():
    data = pd.DataFrame({"point_id": [0, 7, 3], "x": [1.0, 2.0, 3.0]})
    meas = pd.DataFrame({"x": [4.0, 5.0]})
    out = _with_measurements(data, meas)
    assert out["point_id"].tolist() == [0, 7, 3, 8, 9]
    assert out["x"].tolist() == [1.0, 2.0, 3.0, 4.0, 5.0]
    assert "point_id" not in meas  # the caller's frame is left alone
    assert _with_measurements(data[["x"]], meas)["point_id"].tolist()[-2:] == [3, 4]


def test_measured_totals_in_name_order_with_every_violation_and_its_excess():
    camp = cmp.loads(CAMP)
    meas = pd.DataFrame(
        {
            "op_id": [0, 1],
            "status": ["done", "infeasible"],
            "nox_g_h": [25.0, 5.0],
            "fuel_kg_h": [2.0, 4.0],
        }
    )
    excess: dict = {}
    budget_excess: dict = {}
    totals, bad = _violations(camp, meas, np.array([0.5, 0.5]), excess, budget_excess)
    assert list(totals) == ["fuel_kg_h", "nox_g_h"]  # the same order in every process
    assert totals == {"fuel_kg_h": 3.0, "nox_g_h": 15.0}
    assert bad == ["op 1: not measurable", "op 0: nox_g_h = 25", "budget nox_g_h: 15 > 10"]
    assert excess == {0: {"nox_g_h": 5.0}} and budget_excess == {"nox_g_h": 5.0}
