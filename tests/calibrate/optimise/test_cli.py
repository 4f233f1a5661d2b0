"""``calibrate fit`` and ``calibrate optimise`` end to end on a real store (synthetic engine).

The store is made by the bench package's Store with a plan from the plans package; the
"engine" is an analytic function so the test is fast and its optimum known in shape.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from bench.store import PointRecord, Store
from calibrate import campaign as cmp
from calibrate.benchspec import campaign_record
from calibrate.cli import main
from calibrate.planning import plan_from_campaign

CAMPAIGN = """
[campaign]
name = "cli-test"
seed = 3

[factors.soi_deg]
low = -2.0
high = 10.0

[factors.egr_pct]
low = 0.0
high = 50.0

[[operating_points]]
speed_rpm = 1500.0
torque_nm = 50.0
weight = 0.5

[[operating_points]]
speed_rpm = 2500.0
torque_nm = 150.0
weight = 0.3

[[operating_points]]
speed_rpm = 2000.0
torque_nm = 250.0
weight = 0.2

[design]
type = "lhs_maximin"
points = 14
scope = "local"

[responses]
signals = ["fuel_kg_h", "nox_g_h"]
transform = { nox_g_h = "log" }

[model]
type = "auto"
scope = "local"

[optimisation]
objective = "fuel_kg_h"
budget = { nox_g_h = BUDGET }
pareto_points = 4
starts = 3

[maps]
speed_rpm = [1000.0, 2000.0, 3000.0]
torque_nm = [0.0, 150.0, 300.0]
"""


def engine(speed, torque, soi, egr):
    load = 1.0 + torque / 100.0 + speed / 2000.0
    fuel = load * (1.0 + 0.002 * (soi - 6.0) ** 2 + 0.0001 * egr**1.5 / 10 + 0.0004 * egr)
    nox = load * 40.0 * math.exp(0.08 * soi - 0.03 * egr)
    return fuel, nox


def make_store(path, text, *, drop_signal=None, nan_point=None, infeasible=()):
    camp = cmp.loads(text)
    plan = plan_from_campaign(camp)
    store = Store.create(path, campaign_record(camp, text), plan)
    try:
        for r in plan.points.to_dict("records"):
            pid = int(r["point_id"])
            store.mark_running(pid)
            applied = {"soi_deg": r["soi_deg"], "egr_pct": r["egr_pct"]}
            if pid in infeasible:
                store.commit_point(PointRecord(pid, "infeasible", applied=applied, reason="limit"))
                continue
            fuel, nox = engine(r["speed_rpm"], r["torque_nm"], r["soi_deg"], r["egr_pct"])
            means = {"fuel_kg_h": fuel, "nox_g_h": nox, "t_exh_c": 500.0}
            if pid == nan_point:
                means["nox_g_h"] = float("nan")
            if drop_signal:
                means.pop(drop_signal)
            store.commit_point(
                PointRecord(
                    pid, "done", applied=applied, means=means, spreads={k: 0.0 for k in means}
                )
            )
    finally:
        store.close()
    return camp, plan


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    text = CAMPAIGN.replace("BUDGET", "40.0")
    (d / "campaign.toml").write_text(text)
    camp, plan = make_store(d / "store.db", text)
    return d, camp, plan


def test_fit_json_quality_table_and_models(setup, capsys):
    d, _, _ = setup
    rc = main(["fit", "--store", str(d / "store.db"), "--json", "--models-dir", str(d / "models")])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["campaign"] == "cli-test"
    rows = {r["response"]: r for r in out["responses"]}
    assert set(rows) == {"fuel_kg_h", "nox_g_h"}
    for r in rows.values():
        assert r["model"] in ("gp", "poly", "rbf")
        assert r["r2"] > 0.99 and r["loo_rmse"] >= 0 and r["cv_rmse"] is not None
        assert r["n"] == 42
    assert rows["nox_g_h"]["transform"] == "log"
    assert (d / "models" / "manifest.json").is_file()


def test_fit_text_output_default_dir(setup, capsys):
    d, _, _ = setup
    rc = main(["fit", "--store", str(d / "store.db"), str(d / "campaign.toml"), "--no-kfold"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "fuel_kg_h" in text and "LOO RMSE" in text
    assert (d / "store_models" / "manifest.json").is_file()


def test_optimise_writes_result_directory(setup, capsys):
    d, camp, _ = setup
    out = d / "result"
    rc = main(
        [
            "optimise",
            "--store",
            str(d / "store.db"),
            str(d / "campaign.toml"),
            "-o",
            str(out),
            "--json",
        ]
    )
    assert rc == 0
    payload = json.loads(capsys.readouterr().out)
    doc = json.loads((out / "result.json").read_text())
    assert doc["campaign"] == "cli-test"
    assert (
        doc["campaign_hash"] == camp.source_hash == cmp.load_file(d / "campaign.toml").source_hash
    )
    assert payload["totals"] == doc["totals"]
    assert len(doc["points"]) == 3
    assert [p["op_id"] for p in doc["points"]] == [0, 1, 2]
    assert doc["budget"]["nox_g_h"]["used"] <= 40.0 + 1e-6
    assert doc["binding"][0].startswith("budget nox_g_h")
    # the synthetic engine's NOx grows with soi: the budget pushes soi below the fuel optimum
    for p in doc["points"]:
        assert -2.0 <= p["settings"]["soi_deg"] <= 10.0
        assert 0.0 <= p["settings"]["egr_pct"] <= 50.0
        true_fuel, _ = engine(
            p["speed_rpm"], p["torque_nm"], p["settings"]["soi_deg"], p["settings"]["egr_pct"]
        )
        assert p["predicted"]["fuel_kg_h"]["mean"] == pytest.approx(true_fuel, rel=0.01)
    from plant.ecu.formats import load_file

    cal = load_file(out / "calibration.json")
    assert cal["SOI_Main_KF"].value.shape == (3, 3)
    assert cal["EGR_Pos_KF"].unit == "%"
    front = pd.read_csv(out / "pareto.csv")
    assert set(front["op_id"]) == {0, 1, 2}
    assert {"fuel_kg_h", "nox_g_h", "soi_deg", "egr_pct"} <= set(front.columns)
    assert (out / "models" / "manifest.json").is_file()
    assert not [p for p in d.iterdir() if p.name.startswith(".result")]


def test_optimise_with_saved_models_same_answer(setup, capsys):
    d, _, _ = setup
    main(["fit", "--store", str(d / "store.db"), "--models-dir", str(d / "m2"), "--no-kfold"])
    capsys.readouterr()
    rc = main(
        [
            "optimise",
            "--store",
            str(d / "store.db"),
            str(d / "campaign.toml"),
            "--models-dir",
            str(d / "m2"),
            "-o",
            str(d / "r2"),
            "--no-pareto",
            "--json",
        ]
    )
    assert rc == 0
    a = json.loads((d / "r2" / "result.json").read_text())
    b = json.loads((d / "result" / "result.json").read_text())
    assert a["totals"]["fuel_kg_h"] == pytest.approx(b["totals"]["fuel_kg_h"], rel=1e-6)


def test_infeasible_budget_exit_1_names_it(setup, tmp_path, capsys):
    d, _, _ = setup
    (tmp_path / "c.toml").write_text(CAMPAIGN.replace("BUDGET", "1.0"))
    rc = main(
        [
            "optimise",
            "--store",
            str(d / "store.db"),
            str(tmp_path / "c.toml"),
            "-o",
            str(tmp_path / "r"),
            "--no-pareto",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 1
    assert "budget nox_g_h" in err and "least achievable" in err
    assert not (tmp_path / "r").exists()


def test_missing_response_exit_2(tmp_path, capsys):
    text = CAMPAIGN.replace("BUDGET", "40.0")
    make_store(tmp_path / "s.db", text, drop_signal="nox_g_h")
    rc = main(["fit", "--store", str(tmp_path / "s.db")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "nox_g_h" in err and "not in the measured data" in err
    assert len(err.strip().splitlines()) == 1


def test_nan_refused_with_point_id_exit_2(tmp_path, capsys):
    text = CAMPAIGN.replace("BUDGET", "40.0")
    make_store(tmp_path / "s.db", text, nan_point=5)
    rc = main(["fit", "--store", str(tmp_path / "s.db")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "point ids 5" in err and "nox_g_h" in err


def test_too_few_points_exit_2_says_how_many(tmp_path, capsys):
    text = CAMPAIGN.replace("BUDGET", "40.0").replace("points = 14", "points = 3\nmodel_order = 1")
    make_store(tmp_path / "s.db", text)
    rc = main(["fit", "--store", str(tmp_path / "s.db")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "needs at least" in err


def test_missing_store_exit_2(tmp_path, capsys):
    rc = main(["fit", "--store", str(tmp_path / "none.db")])
    assert rc == 2
    assert "does not exist" in capsys.readouterr().err


def test_feasibility_classifier_from_infeasible_points(tmp_path, capsys):
    text = CAMPAIGN.replace("BUDGET", "40.0")
    camp = cmp.loads(text)
    plan = plan_from_campaign(camp)
    bad = plan.points[plan.points["egr_pct"] > 40]["point_id"].astype(int).tolist()
    make_store(tmp_path / "s.db", text, infeasible=bad)
    rc = main(["fit", "--store", str(tmp_path / "s.db"), "--json", "--no-kfold"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["feasibility_classifier"] is True
    from calibrate.fitting import FittedSet

    fs = FittedSet.load(out["models_dir"])
    X = pd.DataFrame(
        {
            "speed_rpm": [1500.0, 1500.0],
            "torque_nm": [50.0, 50.0],
            "soi_deg": [4.0, 4.0],
            "egr_pct": [10.0, 48.0],
        }
    )
    assert fs.feasibility(X).tolist() == [True, False]
    assert np.isfinite(fs.predict(X.assign(op_id=0))["fuel_kg_h"]).all()
