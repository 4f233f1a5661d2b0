"""pc-2.0 air path: the exhaust manifold sits above boost, so the EGR valve has drive.

On a 2.0 L car diesel with a VGT the exhaust pressure upstream of the turbine is clearly above
boost at part and mid load with a moderately closed VGT; that pressure drop drives the
high-pressure EGR loop (20-40 % EGR at part load, 10-25 % at mid load) and makes the NOx-EGR
trade-off the central calibration trade-off. All points hold the brake torque (the fuel is
solved for); timing and rail come from the shipped baseline.
"""

from __future__ import annotations

import numpy as np
import pytest

from plant.ecu.baseline import baseline_tables, settings
from plant.models.steady import steady_state

MODEL = "pc-2.0"


def ss(n: float, tq: float, **factors: float) -> dict:
    return steady_state(MODEL, speed_rpm=n, torque_nm=tq, **factors)


@pytest.mark.parametrize(
    ("n", "tq"),
    [
        (1500.0, 50.0),
        (1500.0, 100.0),
        (1750.0, 150.0),
        (2000.0, 150.0),
        (2500.0, 150.0),
    ],
)
def test_exhaust_above_boost_with_mid_vgt(n, tq):
    """EGR valve closed (the drive available to it), VGT 30 %: p_exh above p_boost by at least
    3 % and 30 mbar at part and mid load."""
    r = ss(n, tq, egr_pct=0.0, vgt_pct=30.0)
    assert r["p_exh_bar"] >= 1.03 * r["p_boost_bar"], r
    assert r["p_exh_bar"] - r["p_boost_bar"] >= 0.03, r


@pytest.mark.parametrize(("n", "tq"), [(1750.0, 150.0), (2000.0, 150.0), (2500.0, 200.0)])
def test_closing_vgt_raises_the_pressure_ratio(n, tq):
    """Closing the VGT from 40 % to 25 % raises p_exh / p_boost into 1.1..1.6 (EGR closed)."""
    mid = ss(n, tq, egr_pct=0.0, vgt_pct=40.0)
    closed = ss(n, tq, egr_pct=0.0, vgt_pct=25.0)
    ratio_mid = mid["p_exh_bar"] / mid["p_boost_bar"]
    ratio_closed = closed["p_exh_bar"] / closed["p_boost_bar"]
    assert ratio_closed > ratio_mid
    assert 1.1 <= ratio_closed <= 1.6


def test_headline_point_has_egr_drive():
    """The point that had no EGR at all before the retune (1750 rpm / 180 Nm, VGT 25 %)."""
    r = ss(1750.0, 180.0, vgt_pct=25.0, egr_pct=20.0)
    assert r["p_exh_bar"] > r["p_boost_bar"] + 0.05
    assert r["egr_rate_pct"] > 5.0


@pytest.mark.parametrize(
    ("n", "tq", "vgt", "rate_min"),
    [
        (1500.0, 50.0, 40.0, 20.0),  # part load
        (2000.0, 150.0, 40.0, 10.0),  # mid load
        (1750.0, 180.0, 25.0, 10.0),  # mid load, VGT closed further
    ],
)
def test_egr_rate_reachable(n, tq, vgt, rate_min):
    rates = [ss(n, tq, vgt_pct=vgt, egr_pct=e)["egr_rate_pct"] for e in (0.0, 30.0, 100.0)]
    assert rates[0] == 0.0
    assert np.all(np.diff(rates) > 0)
    assert rates[-1] >= rate_min


def test_egr_lowers_nox_strongly_at_1750_150():
    vgt = 30.0
    res = [ss(1750.0, 150.0, vgt_pct=vgt, egr_pct=e) for e in (0.0, 10.0, 20.0, 40.0)]
    nox = [r["nox_g_h"] for r in res]
    rate = [r["egr_rate_pct"] for r in res]
    assert np.all(np.diff(rate) > 0)
    assert np.all(np.diff(nox) < 0)
    assert rate[-1] >= 15.0
    assert nox[-1] < 0.35 * nox[0]


def test_egr_costs_lambda_and_soot_at_1750_150():
    """The other side of the trade-off: EGR lowers lambda and raises soot."""
    a = ss(1750.0, 150.0, vgt_pct=30.0, egr_pct=0.0)
    b = ss(1750.0, 150.0, vgt_pct=30.0, egr_pct=40.0)
    assert b["lambda"] < a["lambda"] - 0.2
    assert b["soot_g_h"] > 1.5 * a["soot_g_h"]


def test_shipped_baseline_uses_egr_at_part_and_mid_load():
    """The baseline tables open the valve where EGR is customary and the rate follows."""
    for n, tq, lo in (
        (1500.0, 50.0, 25.0),
        (2000.0, 100.0, 15.0),
        (1750.0, 150.0, 8.0),
        (2000.0, 150.0, 8.0),
    ):
        r = ss(n, tq)
        assert r["egr_pct"] > 0.0, (n, tq)
        assert r["egr_rate_pct"] >= lo, (n, tq, r["egr_rate_pct"])
        assert r["p_exh_bar"] > r["p_boost_bar"], (n, tq)
        assert r["lambda"] >= 1.4, (n, tq)
    # closed at full load
    t = baseline_tables(MODEL)
    assert np.all(t.egr_pct[:, -1] == 0.0)
    assert settings(MODEL, 2000.0, 400.0)["egr_pct"] == 0.0
