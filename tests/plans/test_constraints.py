"""Linear, table and feasibility constraints."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from plans.constraints import (
    FeasibilityConstraint,
    LinearConstraint,
    TableConstraint,
    check_names,
    explain_empty,
    feasible,
    from_dict,
)
from plant.errors import ConfigError, PlanError


def test_linear_constraint_both_sides():
    c = LinearConstraint({"a": 1.0, "b": 2.0}, upper=10.0, lower=2.0)
    df = pd.DataFrame({"a": [0, 4, 1, 0], "b": [0, 3, 4.5, 1]})
    assert c.satisfied(df).tolist() == [False, True, True, True]
    assert c.label == "2 <= a + 2*b <= 10"
    assert LinearConstraint({"a": -1}, lower=-3).label == "-1*a >= -3"


def test_table_constraint_interpolates_and_holds_ends():
    t = TableConstraint("rail_bar", "speed_rpm", [1000, 3000], low=[500, 900], high=[1500, 1900])
    df = pd.DataFrame(
        {"speed_rpm": [2000, 2000, 2000, 500, 4000], "rail_bar": [700, 1000, 1800, 1500, 1900]}
    )
    # at 2000 rpm: 700..1700; below 1000 rpm: 500..1500; above 3000: 900..1900
    assert t.satisfied(df).tolist() == [True, True, False, True, True]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"breakpoints": [1.0]}, "strictly increasing"),
        ({"breakpoints": [2.0, 1.0]}, "strictly increasing"),
        ({"breakpoints": [1.0, 2.0], "low": [1.0]}, "'low' has 1 values"),
        ({"breakpoints": [1.0, 2.0]}, "needs 'low' and/or 'high'"),
        ({"breakpoints": [1.0, 2.0], "low": [3.0, 0.0], "high": [2.0, 1.0]}, "low curve above"),
    ],
)
def test_table_constraint_errors(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        TableConstraint("y", "x", **kwargs)


def test_linear_constraint_errors():
    with pytest.raises(ConfigError, match="upper"):
        LinearConstraint({"a": 1.0})
    with pytest.raises(ConfigError, match="coefficient"):
        LinearConstraint({}, upper=1)
    with pytest.raises(ConfigError, match="lower 3 above upper 1"):
        LinearConstraint({"a": 1.0}, upper=1, lower=3)


def test_unknown_names_listed():
    cons = [
        LinearConstraint({"a": 1, "zz": 1}, upper=1),
        TableConstraint("q", "a", [0, 1], high=[1, 1]),
    ]
    with pytest.raises(ConfigError) as ei:
        check_names(cons, ["a", "b"])
    assert len(ei.value.problems) == 2
    assert "'zz'" in ei.value.problems[0] and "'q'" in ei.value.problems[1]


def test_explain_empty_finds_minimal_conflicting_set():
    df = pd.DataFrame({"a": np.linspace(0, 10, 101), "b": np.linspace(0, 10, 101)[::-1]})
    c1 = LinearConstraint({"a": 1}, upper=3, name="a_low")
    c2 = LinearConstraint({"b": 1}, upper=5, name="b_low")  # needs a >= 5
    c3 = LinearConstraint({"a": 1, "b": 1}, upper=20, name="loose")
    c4 = LinearConstraint({"a": 1}, lower=20, name="impossible")
    assert explain_empty(df, [c3, c1, c2]) == ["a_low", "b_low"]
    assert explain_empty(df, [c1, c4]) == ["impossible"]
    assert explain_empty(df, [c3]) == []


def test_feasibility_model_is_pluggable_and_checked():
    df = pd.DataFrame({"a": [1.0, 5.0, 9.0]})
    fm = FeasibilityConstraint(lambda X: X["a"].to_numpy() < 6, name="learned")
    assert feasible(df, [fm]).tolist() == [True, True, False]
    wrong = FeasibilityConstraint(lambda X: np.ones(2, dtype=bool))
    with pytest.raises(PlanError, match="shape"):
        wrong.satisfied(df)
    with pytest.raises(ConfigError):
        FeasibilityConstraint(42)  # type: ignore[arg-type]
    probs = FeasibilityConstraint(lambda X: np.full(len(X), 0.7), name="probabilities")
    with pytest.raises(PlanError, match="probabilities: must return booleans"):
        probs.satisfied(df)
    ints = FeasibilityConstraint(lambda X: np.array([1, 0, 1]))
    assert ints.satisfied(df).tolist() == [True, False, True]


def test_round_trip_dict():
    c = LinearConstraint({"a": 1, "b": -0.5}, upper=3, name="n")
    assert from_dict(c.to_dict()) == c
    t = TableConstraint("y", "x", [0, 1, 2], low=[0, 1, 1])
    assert from_dict(t.to_dict()) == t
    with pytest.raises(ConfigError, match="unknown constraint kind"):
        from_dict({"kind": "quadratic"})
