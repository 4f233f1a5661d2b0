"""Factors and the coded <-> physical scaling step."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plans.factors import Factor, FactorSpace
from plant.errors import ConfigError, PlanError


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"low": 5.0, "high": 5.0}, "must be below high"),
        ({"low": 6.0, "high": 5.0}, "must be below high"),
        ({"low": 0.0, "high": 10.0, "step": 3.0}, "does not divide the range"),
        ({"low": 0.0, "high": 10.0, "step": -1.0}, "positive"),
        ({"low": 0.0, "high": 10.0, "levels": (1.0,)}, "at least two"),
        ({"low": 0.0, "high": 10.0, "levels": (1.0, 12.0)}, "outside"),
        ({"low": float("nan"), "high": 10.0}, "finite"),
        ({"low": 0.0, "high": 10.0, "step": 1.0, "levels": (1.0, 2.0)}, "either step or levels"),
    ],
)
def test_bad_factor_is_a_clear_error(kwargs, match):
    with pytest.raises(ConfigError, match=match) as ei:
        Factor("x", **kwargs)
    assert "'x'" in str(ei.value) or ei.value.key in ("x", None)


def test_step_and_levels_snap():
    f = Factor("rail_bar", 500, 1900, step=50)
    assert f.n_levels() == 29
    np.testing.assert_allclose(
        f.snap(np.array([500, 524, 526, 1899, 1900])), [500, 500, 550, 1900, 1900]
    )
    g = Factor("g", 0, 10, levels=(0, 2.5, 10))
    np.testing.assert_allclose(g.snap(np.array([1.0, 1.5, 7.0, 6.0])), [0, 2.5, 10, 2.5])
    assert g.on_grid(np.array([2.5, 3.0])).tolist() == [True, False]


def test_scaling_is_one_checked_step(factors):
    space = FactorSpace(factors)
    coded = np.array([[-1, -1, -1, -1], [1, 1, 1, 1], [0, 0, 0, 0]], dtype=float)
    phys = space.to_physical(coded)
    assert phys.columns.tolist() == ["soi_deg", "rail_bar", "egr_pct", "vgt_pct"]
    np.testing.assert_allclose(phys.iloc[0], [-2, 500, 0, 25])
    np.testing.assert_allclose(phys.iloc[1], [10, 1900, 60, 90])
    np.testing.assert_allclose(phys.iloc[2], [4, 1200, 30, 57.5])
    np.testing.assert_allclose(space.to_coded(phys), coded)
    with pytest.raises(PlanError, match=r"leaves -1..\+1 at row 0 egr_pct=1.5"):
        space.to_physical(np.array([[0, 0, 1.5, 0]]))
    with pytest.raises(PlanError, match="shape"):
        space.to_physical(np.zeros((2, 3)))
    with pytest.raises(PlanError, match="non-finite"):
        space.to_physical(np.array([[0, np.nan, 0, 0]]))


def test_discrete_factor_snapped_on_scaling(factors):
    space = FactorSpace(factors)
    phys = space.to_physical(np.array([[0.0, 0.013, 0.0, 0.0]]))
    assert phys["rail_bar"].iloc[0] % 50 == 0


def test_duplicate_factor_names():
    with pytest.raises(ConfigError, match="duplicate"):
        FactorSpace([Factor("a", 0, 1), Factor("a", 0, 2)])


@settings(max_examples=60, deadline=None)
@given(
    low=st.floats(-1e4, 1e4),
    span=st.floats(1e-3, 1e4),
    u=st.lists(st.floats(-1.0, 1.0), min_size=1, max_size=20),
    steps=st.integers(1, 50),
)
def test_scaling_round_trip_and_snapping_stay_in_bounds(low, span, u, steps):
    cont = Factor("c", low, low + span)
    disc = Factor("d", low, low + span, step=span / steps)
    space = FactorSpace([cont, disc])
    coded = np.column_stack([u, u])
    phys = space.to_physical(coded)
    np.testing.assert_allclose(space.to_coded(phys)[:, 0], u, atol=1e-9)
    assert phys["c"].between(cont.low, cont.high).all()
    d = phys["d"].to_numpy()
    assert ((d >= disc.low - 1e-9 * span) & (d <= disc.high + 1e-9 * span)).all()
    assert disc.on_grid(d).all()
