"""Plan files: CSV + TOML sidecar round trip, atomic writes, validation."""

from __future__ import annotations

import tomllib

import numpy as np
import pandas as pd
import pytest

from plans.augment import augment
from plans.constraints import LinearConstraint
from plans.factors import Factor
from plans.generate import DesignSpec, make_plan
from plans.io import check_plan, dumps_toml, read_plan, write_plan
from plans.plan import Plan
from plant.errors import FormatError, PlanError


@pytest.fixture
def plan(factors, constraints, ops):
    p = make_plan(
        factors,
        DesignSpec(points=16, candidates=2000),
        operating_points=ops,
        constraints=constraints,
        seed=9,
    )
    return augment(p, 3, candidates=2000, seed=1)


def test_round_trip_is_exact(plan, tmp_path):
    csv, side = write_plan(plan, tmp_path / "plan.csv")
    assert csv.name == "plan.csv" and side.name == "plan.toml"
    back = read_plan(csv)
    pd.testing.assert_frame_equal(back.points, plan.points, check_dtype=False)
    assert back.factors == plan.factors
    assert back.constraints == plan.constraints
    pd.testing.assert_frame_equal(back.operating_points, plan.operating_points, check_dtype=False)
    assert back.meta["seed"] == 9 and back.meta["design"] == "lhs_maximin"
    assert back.meta["quality"]["summary"] == plan.meta["quality"]["summary"]
    assert [s["stage"] for s in back.meta["stages"]] == [0, 1]
    doc = tomllib.loads(side.read_text())
    assert doc["plan"]["generator"] == "plans.designs.lhs_maximin"
    assert doc["plan"]["version"]
    assert doc["parameters"]["points"] == 16
    # the sidecar path reads the same plan; no temporary files are left behind
    assert len(read_plan(side)) == len(plan)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan.csv", "plan.toml"]
    # header order of the CSV
    head = csv.read_text().splitlines()[0].split(",")
    assert head == [
        "point_id",
        "op_id",
        "speed_rpm",
        "torque_nm",
        "soi_deg",
        "rail_bar",
        "egr_pct",
        "vgt_pct",
        "stage",
        "order",
    ]


def test_augmenting_a_read_plan_uses_its_constraints(plan, tmp_path, constraints):
    write_plan(plan, tmp_path / "p.csv")
    back = read_plan(tmp_path / "p.csv")
    more = augment(back, 2, candidates=1000, seed=3)
    check_plan(more, back.factors, constraints)


@pytest.mark.parametrize(
    "edit, match, line",
    [
        (lambda df: df.drop(columns="egr_pct"), "missing column", 1),
        (lambda df: df.assign(extra=1.0), "not factors of the sidecar", 1),
        (
            lambda df: df.assign(soi_deg=df["soi_deg"].where(df.index != 4, np.nan)),
            "non-numeric or missing",
            6,
        ),
        (
            lambda df: df.assign(point_id=df["point_id"].where(df.index != 7, df["point_id"][0])),
            "repeats",
            9,
        ),
        (lambda df: df.assign(op_id=df["op_id"].where(df.index != 2, 42)), "op_id 42", 4),
        (
            lambda df: df.assign(stage=df["stage"].astype(float).where(df.index != 3, 0.5)),
            "integers",
            5,
        ),
    ],
)
def test_bad_csv_is_a_format_error_with_line(plan, tmp_path, edit, match, line):
    csv, _ = write_plan(plan, tmp_path / "plan.csv")
    df = pd.read_csv(csv)
    edit(df).to_csv(csv, index=False)
    with pytest.raises(FormatError, match=match) as ei:
        read_plan(csv)
    assert ei.value.line == line
    assert str(csv) in str(ei.value)


def test_missing_sidecar(plan, tmp_path):
    csv, side = write_plan(plan, tmp_path / "plan.csv")
    side.unlink()
    with pytest.raises(FormatError, match="does not exist"):
        read_plan(csv)
    side.write_text("this is = not [toml")
    with pytest.raises(FormatError, match="not valid TOML"):
        read_plan(csv)


def test_check_plan_lists_every_problem(plan, factors, constraints):
    pts = plan.points.copy()
    pts.loc[0, "egr_pct"] = 75.0  # out of bounds
    pts.loc[1, "rail_bar"] = 1234.0  # off the 50 bar step
    pts.loc[2, ["egr_pct", "vgt_pct"]] = [59.0, 89.0]  # violates egr + 0.6 vgt <= 95
    bad = Plan(pts, plan.factors, plan.meta, plan.operating_points)
    with pytest.raises(PlanError) as ei:
        check_plan(bad, factors, constraints)
    probs = ei.value.problems
    ids = pts["point_id"].tolist()
    assert f"point {ids[0]}: egr_pct=75 outside 0..60" in probs
    assert any(p.startswith(f"point {ids[1]}: rail_bar=1234 is not one of") for p in probs)
    assert f"point {ids[2]}: violates 'egr_vgt'" in probs
    # unknown / missing factors
    other = [*factors[:3], Factor("fuel_mg", 0, 50)]
    with pytest.raises(PlanError) as ei:
        check_plan(plan, other)
    assert "column 'vgt_pct': not a factor" in ei.value.problems[0]
    assert "factor 'fuel_mg': missing from the plan" in ei.value.problems
    with pytest.raises(PlanError, match="unknown factor"):
        check_plan(plan, factors, [LinearConstraint({"pedal_pct": 1}, upper=1)])
    check_plan(plan, factors, constraints)  # the plan itself is fine


def test_toml_writer_round_trips():
    data = {
        "a": 1,
        "b": 2.5,
        "c": 'x"y',
        "d": [1, 2],
        "e": {"f": True, "g": {"h": 1.0}},
        "t": [{"n": 1, "coef": {"x": 1.0}}, {"n": 2}],
        "skip": None,
    }
    back = tomllib.loads(dumps_toml(data))
    data.pop("skip")
    assert back == data


def test_check_plan_accepts_campaign_like_objects(plan):
    from types import SimpleNamespace as Ns

    facs = {
        "soi_deg": Ns(low=-2.0, high=10.0, unit=None, step=None, levels=None),
        "rail_bar": Ns(low=500.0, high=1900.0, unit=None, step=50.0, levels=None),
        "egr_pct": Ns(low=0.0, high=60.0, unit=None, step=None, levels=None),
        "vgt_pct": Ns(low=25.0, high=80.0, unit=None, step=None, levels=None),
    }
    cons = [
        Ns(
            kind="linear",
            coefficients={"egr_pct": 1.0, "vgt_pct": 0.6},
            upper=95.0,
            lower=None,
            name="egr_vgt",
        )
    ]
    with pytest.raises(PlanError) as ei:
        check_plan(plan, facs, cons)
    assert all("vgt_pct" in p and "outside 25..80" in p for p in ei.value.problems)


def test_failed_write_leaves_the_old_files(plan, tmp_path, monkeypatch):
    import os

    csv, side = write_plan(plan, tmp_path / "plan.csv")
    before = csv.read_text(), side.read_text()
    bigger = augment(plan, 2, candidates=500, seed=5)

    def broken(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken)
    with pytest.raises(OSError, match="disk full"):
        write_plan(bigger, csv)
    assert (csv.read_text(), side.read_text()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan.csv", "plan.toml"]
