"""``calibrate plan`` and the campaign -> plan glue (calibrate.planning)."""

from __future__ import annotations

import json
import sys
import types

import numpy as np
import pandas as pd
import pytest

from calibrate import campaign as cmp
from calibrate import planning
from calibrate.cli import main
from plans.constraints import feasible
from plans.io import read_plan

REF = cmp.example_path("reference")


def _campaign_text(**replace: str) -> str:
    text = REF.read_text()
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    return text


@pytest.fixture
def small(tmp_path):
    """The reference campaign with fewer candidates (fast) written to a temp file."""
    p = tmp_path / "camp.toml"
    p.write_text(_campaign_text(**{"candidates = 10000": "candidates = 1500"}))
    return p


def test_reference_campaign_plan(capsys, tmp_path, small):
    out = tmp_path / "out" / "plan.csv"
    png = tmp_path / "design.png"
    rc = main(["plan", str(small), "-o", str(out), "--plot", str(png), "--json"])
    assert rc == 0
    payload = json.loads(capsys.readouterr().out)
    # 8 operating points clustered from the WLTC x (30 LHS + the start calibration's point)
    assert payload["n_points"] == 248 and payload["n_operating_points"] == 8
    assert payload["design"] == "lhs_maximin" and payload["scope"] == "local"
    q = payload["quality"]
    assert q["n_parameters"] == 15 and q["points_per_parameter"] == pytest.approx(31 / 15, abs=1e-3)
    # the start calibration's point sits among the LHS points of its trust region
    assert 0 < q["d_efficiency"] < 1 and q["min_distance"] > 0.3
    assert len(payload["per_op"]) == 8
    plan = read_plan(out)
    assert (tmp_path / "out" / "plan.toml").is_file()
    assert len(plan) == 248 and plan.meta["campaign"] == "reference"
    camp = cmp.load_file(small)
    planning.check_plan(plan, camp)
    assert feasible(plan.points, planning.constraints(camp)).all()
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the text table has one row per operating point plus the summary
    rc = main(["plan", str(small)])
    text = capsys.readouterr().out
    assert rc == 0 and "D-eff" in text and "worst" in text
    rows = [ln.split() for ln in text.splitlines()]
    assert len([r for r in rows if len(r) == 11 and r[0].isdigit() and r[1].isdigit()]) == 8


def test_same_seed_same_plan_and_seed_override(tmp_path, small):
    small.write_text(small.read_text().replace("points = 30  ", "points = 16  "))
    a, b, c = (tmp_path / f"{n}.csv" for n in "abc")
    assert main(["plan", str(small), "-o", str(a)]) == 0
    assert main(["plan", str(small), "-o", str(b)]) == 0
    assert main(["plan", str(small), "-o", str(c), "--seed", "7"]) == 0
    assert a.read_text() == b.read_text()
    assert a.read_text() != c.read_text()
    assert read_plan(c).meta["seed"] == 7


def test_check_mode(capsys, tmp_path, small):
    out = tmp_path / "plan.csv"
    assert main(["plan", str(small), "-o", str(out)]) == 0
    capsys.readouterr()
    assert main(["plan", str(small), "--check", str(out)]) == 0
    assert "match campaign" in capsys.readouterr().out
    df = pd.read_csv(out)
    df.loc[3, "egr_pct"] = 59.0
    df.loc[3, "vgt_pct"] = 89.0
    df.to_csv(out, index=False)
    assert main(["plan", str(small), "--check", str(out)]) == 2
    err = capsys.readouterr().err
    assert "violates 'egr_vgt'" in err


@pytest.mark.parametrize(
    "old, new, message",
    [
        ("low = -2.0", "low = 12.0", "factors.soi_deg: low (12.0) must be below high"),
        ("step = 10.0", "step = 300.0", "step 300.0 does not divide the range"),
        (
            "coefficients = { egr_pct = 1.0, vgt_pct = 0.6 }",
            "coefficients = { egr_pct = 1.0, fuel_mg = 0.6 }",
            "unknown factor 'fuel_mg'",
        ),
        ("upper = 95.0", "upper = -5.0", "'egr_vgt' leave the design region empty"),
        ("points = 30  ", "points = 10  ", "at least 15 points are needed"),
        ('type = "lhs_maximin"', 'type = "latin_square"', "unknown design 'latin_square'"),
    ],
)
def test_bad_input_exits_2_with_one_line(capsys, tmp_path, old, new, message):
    p = tmp_path / "bad.toml"
    p.write_text(_campaign_text(**{old: new, "candidates = 10000": "candidates = 500"}))
    out = tmp_path / "never.csv"
    assert main(["plan", str(p), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not out.exists()


def test_missing_campaign_file(capsys, tmp_path):
    assert main(["plan", str(tmp_path / "nope.toml")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_operating_grid_and_global_scope(tmp_path):
    text = _campaign_text(
        **{
            "candidates = 10000": "candidates = 1500",
            'scope = "local"': 'scope = "global"',
            "points = 30  ": "points = 60  ",
            "candidates = 1500": "candidates = 1500\nranges = { speed_rpm = [1000.0, 3500.0] }",
        }
    )
    # the reference's load-dependent table constraints narrow VGT/EGR with torque; this test
    # is about speed as a design variable, so it uses the linear constraint only
    text = (
        text.split("# Local ranges")[0]
        + "# ---- operating points"
        + text.split("# ---- operating points", 1)[1]
    )
    head, tail = text.split("# ---- operating points")[0], text.split("# ---- the design")[1]
    text = (
        head
        + (
            "[operating_grid]\nspeed_rpm = [1250.0, 2000.0, 3000.0]\n"
            "torque_nm = [40.0, 200.0]\n\n# ---- the design"
        )
        + tail
    )
    camp = cmp.loads(text)
    ops = planning.operating_points(camp)
    assert len(ops) == 6 and ops["weight"].sum() == pytest.approx(1)
    plan = planning.plan_from_campaign(camp)
    assert len(plan) == 60 and plan.scope == "global"
    assert plan.points["speed_rpm"].between(1000, 3500).all()
    assert plan.points["speed_rpm"].min() < 1250 and plan.points["speed_rpm"].max() > 3000
    assert plan.points["torque_nm"].between(40, 200).all()
    assert plan.points["speed_rpm"].nunique() > 30  # speed is a design variable
    assert plan.meta["quality"]["summary"]["n_parameters"] == 28
    png = planning.plot_plan(plan, tmp_path / "g.png", samples=4000)
    assert png.stat().st_size > 10_000


def test_operating_cycle_uses_the_plant_simulation(monkeypatch):
    calls = {}

    def fake_simulate_cycle(cycle, model="pc-2.0", **kw):
        calls["args"] = (cycle, model)
        t = np.arange(0, 600.0)
        speed = np.where(t < 400, 1500.0, 2600.0)
        torque = np.where(t < 400, 60.0, 180.0)
        speed[:20] = 800.0  # idle, removed by min_torque_nm
        torque[:20] = 0.0
        return types.SimpleNamespace(
            trace=pd.DataFrame({"time_s": t, "speed_rpm": speed, "torque_nm": torque})
        )

    fake = types.ModuleType("plant.simulation")
    fake.simulate_cycle = fake_simulate_cycle
    monkeypatch.setitem(sys.modules, "plant.simulation", fake)
    text = _campaign_text(**{"candidates = 10000": "candidates = 1000"})
    # the reference's load-dependent table constraints narrow VGT/EGR with torque; this test
    # is about speed as a design variable, so it uses the linear constraint only
    text = (
        text.split("# Local ranges")[0]
        + "# ---- operating points"
        + text.split("# ---- operating points", 1)[1]
    )
    head, tail = text.split("# ---- operating points")[0], text.split("# ---- the design")[1]
    text = (
        head
        + (
            '[operating_cycle]\ncycle = "nedc"\npoints = 2\nmin_torque_nm = 10.0\n\n'
            "# ---- the design"
        )
        + tail
    )
    camp = cmp.loads(text)
    ops = planning.operating_points(camp)
    assert calls["args"] == ("nedc", "pc-2.0")
    np.testing.assert_allclose(ops[["speed_rpm", "torque_nm"]], [[1500, 60], [2600, 180]])
    np.testing.assert_allclose(ops["weight"], [380 / 580, 200 / 580], atol=0.01)
    plan = planning.plan_from_campaign(camp, operating_points=ops)
    assert len(plan) == 62  # 2 x (30 LHS + the start calibration's settings)


def test_no_operating_points_is_bad_input(capsys, tmp_path):
    text = _campaign_text()
    # the reference's load-dependent table constraints narrow VGT/EGR with torque; this test
    # is about speed as a design variable, so it uses the linear constraint only
    text = (
        text.split("# Local ranges")[0]
        + "# ---- operating points"
        + text.split("# ---- operating points", 1)[1]
    )
    head, tail = text.split("# ---- operating points")[0], text.split("# ---- the design")[1]
    p = tmp_path / "noops.toml"
    p.write_text(head + "# ---- the design" + tail)
    assert main(["plan", str(p)]) == 2
    assert "no operating points" in capsys.readouterr().err


def test_plan_from_campaign_honours_a_feasibility_model(small):
    camp = cmp.load_file(small)
    plan = planning.plan_from_campaign(
        camp, feasibility=lambda X: (X["rail_bar"] <= 1500.0).to_numpy()
    )
    assert (plan.points["rail_bar"] <= 1500.0).all()
    planning.check_plan(plan, camp)


def test_augment_mode_adds_a_stage(capsys, tmp_path, small):
    small.write_text(small.read_text().replace("points = 30  ", "points = 16  "))
    first, second = tmp_path / "p1.csv", tmp_path / "p2.csv"
    assert main(["plan", str(small), "-o", str(first)]) == 0
    capsys.readouterr()
    rc = main(
        [
            "plan",
            str(small),
            "--augment",
            str(first),
            "--new",
            "3",
            "--infeasible",
            "0, 5",
            "--method",
            "d_optimal",
            "-o",
            str(second),
            "--json",
        ]
    )
    assert rc == 0
    payload = json.loads(capsys.readouterr().out)
    # 8 x (16 LHS + the start point) + 3 new points per operating point
    assert payload["stages"] == [0, 1] and payload["n_points"] == 8 * 20
    old, new = read_plan(first), read_plan(second)
    pd.testing.assert_frame_equal(new.points[new.points["stage"] == 0], old.points)
    assert (new.points["stage"] == 1).sum() == 24
    planning.check_plan(new, cmp.load_file(small))
    assert main(["plan", str(small), "--augment", str(first), "--infeasible", "a,b"]) == 2
    assert "--infeasible" in capsys.readouterr().err
