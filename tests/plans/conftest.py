"""Shared fixtures of the plans tests: the reference factors, a constraint, operating points."""

from __future__ import annotations

import pytest

from plans.constraints import LinearConstraint, TableConstraint
from plans.factors import Factor
from plans.operating import explicit_points


@pytest.fixture
def factors() -> list[Factor]:
    return [
        Factor("soi_deg", -2.0, 10.0, unit="degCA"),
        Factor("rail_bar", 500.0, 1900.0, unit="bar", step=50.0),
        Factor("egr_pct", 0.0, 60.0, unit="%"),
        Factor("vgt_pct", 25.0, 90.0, unit="%"),
    ]


@pytest.fixture
def constraints() -> list:
    return [
        LinearConstraint({"egr_pct": 1.0, "vgt_pct": 0.6}, upper=95.0, name="egr_vgt"),
        TableConstraint(
            "rail_bar",
            "speed_rpm",
            [1000.0, 3000.0],
            low=[500.0, 900.0],
            high=[1500.0, 1900.0],
            name="rail_over_speed",
        ),
    ]


@pytest.fixture
def ops():
    return explicit_points(
        [
            {"speed_rpm": 1250, "torque_nm": 40, "weight": 2},
            {"speed_rpm": 2000, "torque_nm": 150, "weight": 1},
            {"speed_rpm": 3000, "torque_nm": 90, "weight": 1},
        ]
    )


@pytest.fixture(autouse=True)
def _one_blas_thread():
    """Plan generation multiplies small matrices: threaded BLAS only adds contention."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield
