"""The reference's calibration-factor trend table, each trend at several operating points.

All comparisons hold the brake torque (steady_state solves for the fuel), the other factors at
the baseline calibration of the point. The timing, rail and VGT trends are checked on both
presets; the EGR trends on pc-2.0 (the default plant the campaigns run on).
"""

from __future__ import annotations

import numpy as np
import pytest

from plant.ecu.baseline import settings
from plant.models.steady import steady_state

MODEL = "pc-2.0"
#: part-load and mid-load points (speed rpm, torque Nm)
POINTS = [(1500.0, 60.0), (2000.0, 150.0), (2500.0, 230.0)]
HD_POINTS = [(1000.0, 400.0), (1400.0, 900.0), (1800.0, 1300.0)]
#: (model, point) for the trends checked on both presets
CASES = [(MODEL, pt) for pt in POINTS] + [("hd-12.7", pt) for pt in HD_POINTS]


def ss(n, tq, model=MODEL, **factors):
    base = settings(model, n, tq)
    base.update(factors)
    return steady_state(model, speed_rpm=n, torque_nm=tq, **base)


@pytest.fixture(scope="module")
def soi_sweeps():
    out = {}
    for model, (n, tq) in CASES:
        sois = np.arange(-4.0, 14.01, 1.0)
        out[(model, (n, tq))] = (sois, [ss(n, tq, model, soi_deg=s) for s in sois])
    return out


@pytest.mark.parametrize(("model", "point"), CASES)
def test_soi_interior_bsfc_optimum_near_mbt(soi_sweeps, model, point):
    sois, res = soi_sweeps[(model, point)]
    bsfc = np.array([r["bsfc_g_kwh"] for r in res])
    k = int(bsfc.argmin())
    assert 0 < k < len(sois) - 1  # interior optimum
    assert bsfc[0] > bsfc[k] * 1.01 and bsfc[-1] > bsfc[k] * 1.01
    # torque held exactly while the fuel changes
    assert all(abs(r["torque_nm"] - point[1]) < 0.1 for r in res)


@pytest.mark.parametrize(("model", "point"), CASES)
def test_soi_advance_raises_nox_and_pcp_lowers_texh(soi_sweeps, model, point):
    _sois, res = soi_sweeps[(model, point)]
    nox = np.array([r["nox_g_h"] for r in res])
    pcp = np.array([r["pcp_bar"] for r in res])
    texh = np.array([r["t_exh_c"] for r in res])
    assert np.all(np.diff(nox) > 0) and nox[-1] > 1.5 * nox[0]
    assert np.all(np.diff(pcp) > 0)
    assert np.all(np.diff(texh) < 0) and texh[0] - texh[-1] > 20.0


@pytest.mark.parametrize(("model", "point"), CASES)
def test_soi_retard_raises_soot(soi_sweeps, model, point):
    _sois, res = soi_sweeps[(model, point)]
    soot = np.array([r["soot_g_h"] for r in res])
    assert np.all(np.diff(soot) < 0) and soot[0] > 1.5 * soot[-1]


@pytest.mark.parametrize(("model", "point"), CASES)
def test_rail_lowers_soot_raises_nox_a_little(model, point):
    n, tq = point
    lo, hi = ss(n, tq, model, rail_bar=600.0), ss(n, tq, model, rail_bar=1800.0)
    assert hi["soot_g_h"] < 0.7 * lo["soot_g_h"]
    assert 1.0 < hi["nox_g_h"] / lo["nox_g_h"] < 1.4


@pytest.mark.parametrize("n", [1250.0, 1750.0])
def test_rail_costs_bsfc_at_light_load(n):
    tq = 30.0
    lo, hi = ss(n, tq, rail_bar=400.0), ss(n, tq, rail_bar=1600.0)
    assert hi["bsfc_g_kwh"] > lo["bsfc_g_kwh"] * 1.003  # a little pump work
    assert hi["bsfc_g_kwh"] < lo["bsfc_g_kwh"] * 1.08


@pytest.mark.parametrize("point", [(1500.0, 60.0), (2000.0, 100.0)])
def test_egr_lowers_o2_nox_lambda_raises_soot(point):
    n, tq = point
    vgt = settings(MODEL, n, tq)["vgt_pct"]
    res = [ss(n, tq, egr_pct=e, vgt_pct=vgt) for e in (0.0, 15.0, 30.0, 60.0)]
    rate = [r["egr_rate_pct"] for r in res]
    lam = [r["lambda"] for r in res]
    nox = [r["nox_g_h"] for r in res]
    soot = [r["soot_g_h"] for r in res]
    assert rate[0] == 0.0 and rate[-1] > 20.0
    assert np.all(np.diff(rate) > 0)
    assert np.all(np.diff(lam) < 0)
    assert np.all(np.diff(nox) < 0) and nox[-1] < 0.4 * nox[0]  # strongly
    assert np.all(np.diff(soot) > 0)


def test_egr_soot_penalty_larger_at_low_lambda():
    """Same EGR valve step: the relative soot rise is larger where lambda is lower."""
    rel = []
    lams = []
    for n, tq in ((1500.0, 40.0), (2000.0, 120.0)):
        vgt = 30.0
        a = ss(n, tq, egr_pct=0.0, vgt_pct=vgt)
        b = ss(n, tq, egr_pct=25.0, vgt_pct=vgt)
        lams.append(a["lambda"])
        rel.append((b["soot_g_h"] - a["soot_g_h"]) / a["soot_g_h"] / max(b["egr_rate_pct"], 1e-9))
    assert lams[1] < lams[0]
    assert rel[1] > rel[0]


@pytest.mark.parametrize(("model", "point"), [*CASES, (MODEL, (3500.0, 200.0))])
def test_vgt_closing_raises_boost_backpressure_and_turbo_speed(model, point):
    n, tq = point
    res = [ss(n, tq, model, vgt_pct=v, egr_pct=0.0) for v in (90.0, 70.0, 50.0, 35.0)]
    boost = [r["p_boost_bar"] for r in res]
    pexh = [r["p_exh_bar"] for r in res]
    turbo = [r["turbo_krpm"] for r in res]
    assert np.all(np.diff(boost) > 0)
    assert np.all(np.diff(pexh) > 0)
    assert np.all(np.diff(turbo) > 0)


@pytest.mark.parametrize("point", [(1250.0, 30.0), (1500.0, 40.0), (2000.0, 40.0)])
def test_vgt_closing_costs_pumping_work_at_light_load(point):
    """Where the turbocharger is far from its efficient region (light load, where the VGT is
    used to drive EGR), closing it raises the back-pressure more than the boost. (At higher
    load the efficient car turbo can give boost above back-pressure: positive scavenging.)"""
    n, tq = point
    res = [ss(n, tq, vgt_pct=v, egr_pct=0.0) for v in (90.0, 60.0, 40.0, 25.0)]
    pump = [r["p_exh_bar"] - r["p_boost_bar"] for r in res]
    fuel = [r["fuel_mg"] for r in res]
    assert np.all(np.diff(pump) > 0)
    assert fuel[-1] > fuel[0]  # the pumping work costs fuel


@pytest.mark.parametrize("point", [(1500.0, 60.0), (2000.0, 100.0)])
def test_vgt_closing_raises_egr_drive(point):
    n, tq = point
    res = [ss(n, tq, vgt_pct=v, egr_pct=30.0) for v in (80.0, 50.0, 30.0)]
    rate = [r["egr_rate_pct"] for r in res]
    assert np.all(np.diff(rate) > 0)


def test_soot_is_bounded_by_the_emission_index_saturation() -> None:
    """Fuel-rich corners (closed VGT, open EGR, high load) stay below EI_max x fuel."""
    from plant.models.combustion import SOOT_EI_MAX

    r = steady_state(speed_rpm=3000, torque_nm=200, vgt_pct=25, egr_pct=40)
    assert r["soot_g_h"] <= SOOT_EI_MAX * r["fuel_kg_h"] + 1e-9
    assert r["soot_g_h"] < 1000.0
