"""Cycle targets: parsing, mg/km <-> g/h translation, checks and budget re-scaling."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from calibrate import cyclecal
from calibrate.campaign import example_path, loads
from plans.operating import cycle_points
from plant.errors import ConfigError

BASE = example_path("small").read_text()


def _camp(extra: str):
    return loads(BASE + "\n" + extra)


def test_relative_and_absolute_targets_resolve_against_the_start_figure():
    c = _camp(
        '[targets]\nnox_mg_km = { max = "0.75 * start" }\nsoot_mg_km = { max = 40.0 }\n'
        '[targets.wltc3b]\nnox_mg_km = { max = "0.6*start" }\n'
    )
    nedc = c.targets.for_cycle("nedc")
    assert nedc["nox_mg_km"].resolve(400.0) == (None, 300.0)
    assert nedc["soot_mg_km"].resolve(55.0) == (None, 40.0)
    assert c.targets.for_cycle("wltc3b")["nox_mg_km"].resolve(500.0) == (None, 300.0)
    assert c.targets.for_cycle("my_cycle.csv") == nedc  # no override for that cycle


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ('[targets]\nnox_mg_km = { max = "0.75 * baseline" }', "'0.75 * baseline'"),
        ('[targets]\nnox_mg_km = { max = "-1 * start" }', "positive factor"),
        ("[targets]\nhc_mg_km = { max = 3.0 }", "hc_mg_km: unknown cycle figure"),
        ("[targets]\nnox_mg_km = {}", "needs 'max' and/or 'min'"),
        ('[targets.nedc]\nfoo = { max = "start" }', "nedc.foo: unknown cycle figure"),
    ],
)
def test_bad_targets_are_refused_with_the_key_and_the_reason(text, needle):
    with pytest.raises(ConfigError) as ei:
        _camp(text)
    assert needle in str(ei.value)


def test_a_target_needs_its_response_modelled():
    text = BASE.replace('"fuel_kg_h", "nox_g_h", "soot_g_h", "t_exh_c"', '"fuel_kg_h", "t_exh_c"')
    text = text.replace("soot_g_h = { max = 50.0 }, ", "")
    with pytest.raises(ConfigError, match=r"needs 'nox_g_h' among responses\.signals"):
        loads(text + '\n[targets]\nnox_mg_km = { max = "0.8 * start" }\n')


def test_mg_per_km_and_weighted_g_per_h_convert_both_ways():
    # 120 g/h for 1000 fired seconds over 10 km = 3.333 g/km = 3333 mg/km
    fig = cyclecal.figure_from_weighted(120.0, fired_s=1000.0, distance_km=10.0)
    assert fig == pytest.approx(3333.333, rel=1e-6)
    # a cycle driven at 1.2 x its quasi-static estimate
    fig2 = cyclecal.figure_from_weighted(120.0, fired_s=1000.0, distance_km=10.0, ratio=1.2)
    assert fig2 == pytest.approx(4000.0)
    # the budget of a 25 % cut is 75 % of the start's weighted rate, whatever the ratio
    b = cyclecal.budget_from_target(0.75 * fig2, fig2, 120.0)
    assert b == pytest.approx(90.0)
    back = cyclecal.figure_from_weighted(b, fired_s=1000.0, distance_km=10.0, ratio=1.2)
    assert back == pytest.approx(0.75 * fig2)
    with pytest.raises(ConfigError):
        cyclecal.budget_from_target(1.0, 0.0, 1.0)


def test_initial_budgets_skip_the_objective_and_use_the_tuning_cycle():
    c = _camp(
        '[targets]\nnox_mg_km = { max = "0.75 * start" }\nfuel_l_100km = { max = "1.01 * start" }\n'
    )
    start = {"nedc": {"nox_mg_km": 400.0, "fuel_l_100km": 5.0}}
    b = cyclecal.initial_budgets(c, start, {"nox_g_h": 80.0, "fuel_kg_h": 2.0})
    assert b == {"nox_g_h": pytest.approx(60.0)}


def test_checks_say_met_or_missed_and_rescaling_moves_budgets_by_the_measured_miss():
    c = _camp('[targets]\nnox_mg_km = { max = "0.75 * start" }\nsoot_mg_km = { max = "start" }\n')
    start = {"nedc": {"nox_mg_km": 400.0, "soot_mg_km": 40.0}}
    checks = cyclecal.check_targets(c, {"nedc": {"nox_mg_km": 330.0, "soot_mg_km": 36.0}}, start)
    by = {ch.figure: ch for ch in checks}
    assert not by["nox_mg_km"].met and by["soot_mg_km"].met
    assert by["nox_mg_km"].ratio == pytest.approx(300.0 / 330.0)
    new = cyclecal._rescale({"nox_g_h": 60.0, "soot_g_h": 5.0}, checks)
    assert new["nox_g_h"] == pytest.approx(60.0 * 300 / 330 * 0.995)  # tightened by the miss
    assert new["soot_g_h"] > 5.0  # slack handed back (bounded)
    nan = cyclecal.check_targets(c, {"nedc": {"nox_mg_km": math.nan, "soot_mg_km": 1.0}}, start)
    assert not nan[0].met  # a figure that could not be measured never passes


def test_cycle_weights_are_time_shares_of_the_fired_cycle():
    # synthetic cycle: 300 s at (1500, 50), 100 s at (2500, 150), 200 s idle (0 Nm)
    t = np.arange(600.0)
    s = np.r_[np.full(300, 1500.0), np.full(100, 2500.0), np.full(200, 800.0)]
    q = np.r_[np.full(300, 50.0), np.full(100, 150.0), np.zeros(200)]
    ops = cycle_points(t, s + np.tile([0, 1], 300), q, 2, min_torque_nm=5.0)
    assert ops["weight"].tolist() == pytest.approx([0.75, 0.25])
    assert ops["speed_rpm"].round(-1).tolist() == [1500.0, 2500.0]
    share = cyclecal.fired_share(
        pd.DataFrame({"time_s": t, "speed_rpm": s, "torque_nm": q}), min_torque_nm=5.0
    )
    assert share == {"fired_s": 400.0, "duration_s": 600.0}


def test_rescaling_takes_a_secant_step_once_two_rounds_are_known():
    c = _camp('[targets]\nnox_mg_km = { max = "0.75 * start" }\n')
    start = {"nedc": {"nox_mg_km": 400.0}}

    def rnd(i, budget, measured):
        checks = cyclecal.check_targets(c, {"nedc": {"nox_mg_km": measured}}, start)
        return cyclecal.GateRound(i, {"nox_g_h": budget}, {}, {}, checks)

    # the cycle follows the budget only partly: 8 mg/km per g/h, and 0.75 * 400 = 300 wanted
    r0, r1 = rnd(0, 20.0, 334.0), rnd(1, 19.0, 326.0)
    step = cyclecal._rescale({"nox_g_h": 19.0}, r1.checks, [r0, r1])
    assert step["nox_g_h"] == pytest.approx((19.0 + (0.995 * 300 - 326) / 8.0) * 0.995)
    # a first round (or a slope of the wrong sign): proportional, bounded to x0.7
    assert cyclecal._rescale({"nox_g_h": 19.0}, r1.checks, [r1])["nox_g_h"] == pytest.approx(
        19.0 * 300 / 326 * 0.995
    )
    far = rnd(1, 19.0, 900.0)
    assert cyclecal._rescale({"nox_g_h": 19.0}, far.checks, [far])["nox_g_h"] == pytest.approx(
        0.7 * 19.0 * 0.995
    )


def test_the_points_are_asked_for_more_where_they_represent_only_part_of_the_cycle():
    c = _camp('[targets]\nnox_mg_km = { max = "0.75 * start" }\n')
    # quasi-static estimate: 30 g/h over 1000 fired s and 20 km = 416.7 mg/km of 600 driven
    start = {"nedc": {"nox_mg_km": 600.0, "fired_s": 1000.0, "distance_km": 20.0}}
    share = cyclecal.represented_share(start["nedc"], "nox_mg_km", 30.0)
    assert share == pytest.approx(416.667 / 600, rel=1e-4)
    b = cyclecal.initial_budgets(c, start, {"nox_g_h": 30.0, "fuel_kg_h": 3.0})
    # the unrepresented 30.6 % stays: the points must cut 25 % / 0.694 = 36 %
    assert b["nox_g_h"] == pytest.approx(30.0 * (1 - 0.25 / share))


def test_plan_names_explicit_weights_far_from_the_cycle_time_share():
    from calibrate.planning import weight_mismatch

    c = _camp('[targets]\nnox_mg_km = { max = "0.75 * start" }\n')
    ops = pd.DataFrame(
        {"speed_rpm": [1500.0, 2250.0], "torque_nm": [80.0, 150.0], "weight": [0.2, 0.8]}
    )
    # the cycle spends 90 % of its fired time near the first point
    t = np.arange(1000.0)
    s = np.r_[np.full(900, 1450.0), np.full(100, 2300.0)]
    q = np.r_[np.full(900, 70.0), np.full(100, 140.0)]
    lines = weight_mismatch(c, ops, pd.DataFrame({"time_s": t, "speed_rpm": s, "torque_nm": q}))
    assert len(lines) == 2 and "weight 0.200 but 0.900" in lines[0]
    fair = ops.assign(weight=[0.88, 0.12])
    trace = pd.DataFrame({"time_s": t, "speed_rpm": s, "torque_nm": q})
    assert weight_mismatch(c, fair, trace) == []


def test_csv_cycles_are_found_beside_the_campaign_file(tmp_path, monkeypatch):
    """Relative CSV cycle paths in a campaign are taken from the campaign file's folder (as
    its FMU is), so the campaign runs the same from any working directory."""
    from calibrate.campaign import load_file
    from plant.cycles import load_cycle

    (tmp_path / "cycles").mkdir()
    (tmp_path / "cycles" / "urban.csv").write_text("time_s,speed_kmh\n0,0\n10,30\n20,0\n")
    assert '[validate]\ncycle = "nedc"' in BASE
    text = BASE.replace(
        '[validate]\ncycle = "nedc"', '[validate]\ncycles = ["cycles/urban.csv", "nedc"]'
    )
    camp_file = tmp_path / "camp.toml"
    camp_file.write_text(text + '\n[targets.urban]\nnox_mg_km = { max = "0.9 * start" }\n')
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    camp = load_file(camp_file)
    cycles = camp.validate_.cycle_list()
    assert cycles[0] == str(tmp_path / "cycles" / "urban.csv") and cycles[1] == "nedc"
    assert len(load_cycle(cycles[0])) == 3
    assert "nox_mg_km" in camp.targets.for_cycle(cycles[0])  # overrides keyed by the stem
