"""End to end: ``calibrate run`` on the small campaign, its files, and the refusals around it.

Most tests read the output of the session fixture ``small_run`` (one real run: plan, bench on
an embedded plant subprocess over UDP, fit, optimise, export, validate, report); the re-run
test repeats the same command on a copy of that directory.
"""

from __future__ import annotations

import base64
import csv
import json
import re
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from calibrate.campaign import example_path
from calibrate.campaign import load_file as load_campaign
from calibrate.cli import main
from calibrate.exporting import models_hash
from calibrate.fitting import FittedSet
from plant.ecu.ecu import baseline_calibration
from plant.ecu.formats import load_file
from plant.executive import Plant

pytestmark = [pytest.mark.slow, pytest.mark.network, pytest.mark.timeout(900)]

#: Every file ``calibrate run`` writes into DIR (directories end in "/").
EXPECTED = (
    "plan.csv",
    "store.db",
    "models/",
    "models/manifest.json",
    "result/",
    "result/result.json",
    "result/calibration.json",
    "result/pareto.csv",
    "result/models/",
    "result/models/manifest.json",
    "calibration.dcm",
    "calibration.cdfx",
    "validation/",
    "validation/validation.json",
    "validation/traces.csv.gz",
    "report/",
    "report/report.html",
)
PNG = b"\x89PNG\r\n\x1a\n"


def _result(run) -> dict:
    return json.loads((run.directory / "result" / "result.json").read_text(encoding="utf-8"))


def _plan_rows(path: Path) -> int:
    with path.open(newline="", encoding="utf-8") as fh:
        return sum(1 for row in csv.reader(fh) if row and not row[0].startswith("#")) - 1


def _store_points(path: Path) -> list[tuple]:
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        return con.execute(
            "SELECT point_id, status, attempts, started, finished FROM points ORDER BY point_id"
        ).fetchall()
    finally:
        con.close()


# --- files and summary -----------------------------------------------------------------------
def test_every_file_is_written(small_run):
    d = small_run.directory
    for rel in EXPECTED:
        p = d / rel.rstrip("/")
        assert p.is_dir() if rel.endswith("/") else p.is_file() and p.stat().st_size > 0, rel
    assert small_run.summary["complete"] is True
    for f in small_run.summary["files"]:
        assert Path(f).exists(), f
    # the report's figures are written next to it
    camp = load_campaign(small_run.campaign)
    pngs = {p.name for p in (d / "report").glob("*.png")}
    assert {"design.png", "pareto.png", "validation.png"} <= pngs
    assert {f"fit_{r}.png" for r in camp.responses.signals} <= pngs
    assert {f"map_{lab}.png" for lab in camp.maps.labels.values()} <= pngs
    assert {"slices_op0.png", "slices_op1.png"} <= pngs
    # nothing half-written is left behind
    assert not [p for p in d.rglob("*") if p.name.endswith(".tmp")]


def test_summary_counts_add_up_to_the_plan(small_run):
    s = small_run.summary
    c = s["bench"]["counts"]
    n_plan = _plan_rows(small_run.directory / "plan.csv")
    camp = load_campaign(small_run.campaign)
    assert n_plan == camp.design.points * len(camp.operating_points) == 24
    assert c["total"] == n_plan
    assert c["done"] + c["infeasible"] + c["unstable"] + c["failed"] == n_plan
    assert c["pending"] == c["running"] == 0
    assert c["done"] >= n_plan - 2  # the small campaign stays well inside the limits
    assert set(s["stages"]) == {"plan", "bench", "fit", "optimise", "export", "validate", "report"}
    assert s["wall_s"] == pytest.approx(sum(s["stages"].values()), abs=0.05)
    assert {m["n"] for m in s["models"]} == {c["done"]}


def test_interrupted_run_resumes_without_measuring_twice(small_run):
    first = small_run.interrupted
    assert first["complete"] is False
    c = first["bench"]["counts"]
    assert c["done"] + c["infeasible"] + c["unstable"] + c["failed"] == small_run.first_points
    assert c["pending"] == c["total"] - small_run.first_points
    assert "models" not in first  # later stages wait until the bench is complete
    # the second invocation reused the plan and measured only the remaining points, once each
    assert small_run.summary["stages"]["plan"] == 0.0
    rows = _store_points(small_run.directory / "store.db")
    assert len(rows) == c["total"]
    assert all(r[2] == 1 for r in rows), "a point was measured more than once"


def test_models_are_good(small_run):
    camp = load_campaign(small_run.campaign)
    by_resp = {m["response"]: m for m in small_run.summary["models"]}
    assert set(by_resp) == set(camp.responses.signals)
    for name, m in by_resp.items():
        assert m["r2"] > 0.98, name
        assert np.isfinite(m["loo_rmse"]) and m["loo_rmse"] >= 0, name
    fitted = FittedSet.load(small_run.directory / "result" / "models")
    for row in fitted.quality_table():
        name = row["response"]
        # leave-one-out: predictive, not only a good fit of the training points. With 12
        # points per operating point NOx (strongly non-linear in EGR) is the weakest model
        # (LOO R2 about 0.7-0.9 as the plant evolves); fuel and exhaust temperature are smooth.
        assert row["loo_r2"] > (0.95 if name in ("fuel_kg_h", "t_exh_c") else 0.5), name
        assert row["loo_rmse"] == pytest.approx(by_resp[name]["loo_rmse"])
        # the automatic choice took the candidate with the lowest cross-validated error
        scores = {k: v for k, v in row["scores"].items() if not isinstance(v, str)}
        assert row["model"] == min(scores, key=scores.get), (name, scores)


# --- export --------------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", ["dcm", "cdfx"])
def test_exported_files_read_back_equal_to_the_result(small_run, fmt):
    d = small_run.directory
    ref = load_file(d / "result" / "calibration.json")
    got = load_file(d / f"calibration.{fmt}")
    camp = load_campaign(small_run.campaign)
    assert sorted(ref.names()) == sorted(got.names()) == sorted(camp.maps.labels.values())
    for name in ref.names():
        assert got[name].equals(ref[name]), (name, got[name].differences(ref[name]))
        lab = got[name]
        assert list(lab.x.values) == camp.maps.speed_rpm
        assert list(lab.y.values) == camp.maps.torque_nm
    prov = got.provenance
    assert prov["campaign"] == "small"
    assert prov["campaign_hash"] == camp.source_hash
    assert prov["model_hash"] == models_hash(d / "result" / "models")


@pytest.mark.parametrize("fmt", ["dcm", "cdfx"])
def test_ecu_on_the_exported_map_reproduces_the_optimum(small_run, fmt):
    """The plant's ECU, started on the exported file, sets what the optimiser chose."""
    doc = _result(small_run)
    tol = {m["factor"]: m["max_residual"] for m in doc["maps"]}
    assert all(v < 1.0 for v in tol.values()), tol  # the smoothed map passes near the optima
    base = baseline_calibration("pc-2.0")
    pl = Plant(calibration=small_run.directory / f"calibration.{fmt}", noise=False)
    assert doc["points"]
    for p in doc["points"]:
        pl.set_inputs(dyno_mode="speed", dyno_value=p["speed_rpm"], torque_demand_nm=p["torque_nm"])
        pl.step(3000)
        t = pl.truth()
        assert t["speed_rpm"] == pytest.approx(p["speed_rpm"], abs=1.0)
        for factor, value in p["settings"].items():
            assert t[factor] == pytest.approx(value, abs=tol[factor] + 1e-6), (p["op_id"], factor)
        # factors the campaign did not calibrate stay on the baseline maps
        assert t["rail_bar"] == pytest.approx(base.RailP_Set_KF(p["speed_rpm"], p["torque_nm"]))
        assert t["vgt_pct"] == pytest.approx(base.VGT_Pos_KF(p["speed_rpm"], p["torque_nm"]))


# --- report ----------------------------------------------------------------------------------
def test_report_html_embeds_the_figures(small_run):
    rdir = small_run.directory / "report"
    text = (rdir / "report.html").read_text(encoding="utf-8")
    images = re.findall(r'<img alt="([^"]+)" src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    names = {n for n, _ in images}
    assert len(images) == len(list(rdir.glob("*.png")))
    for name, b64 in images:
        data = base64.b64decode(b64, validate=True)
        assert data.startswith(PNG)
        assert data == (rdir / f"{name}.png").read_bytes(), name
    assert {"design", "pareto", "validation", "map_SOI_Main_KF", "map_EGR_Pos_KF"} <= names
    for heading in (
        "Campaign",
        "Design",
        "Models",
        "Optimum",
        "Pareto fronts",
        "Maps",
        "Drive-cycle validation",
    ):
        assert f"<h2>{heading}</h2>" in text, heading
    assert "small" in text and "<script" not in text  # self-contained, static


def test_validation_compares_new_and_baseline(small_run):
    val = small_run.summary["validate"]
    assert set(val) == {"new", "baseline"}
    for run in val.values():
        assert 3.0 < run["fuel_l_100km"] < 10.0
        assert run["co2_g_km"] > 0 and run["nox_mg_km"] > 0
    doc = json.loads((small_run.directory / "validation" / "validation.json").read_text())
    assert doc["cycle"] == "nedc"


# --- re-run ----------------------------------------------------------------------------------
def test_rerun_of_the_same_command_resumes(small_run, tmp_path, calibrate_cli, calibrate_json):
    """Re-running the finished command measures nothing new and gives the same results."""
    work = tmp_path / "rerun"
    shutil.copytree(small_run.directory, work)
    before = _store_points(work / "store.db")
    s = calibrate_json(["run", str(small_run.campaign), "-o", str(work)], cwd=tmp_path)
    assert s["complete"] is True
    assert s["stages"]["plan"] == 0.0
    assert s["bench"]["counts"] == small_run.summary["bench"]["counts"]
    assert not s["bench"].get("wall_s")  # the bench had nothing to run
    assert _store_points(work / "store.db") == before  # no point touched
    old, new = _result(small_run), json.loads((work / "result" / "result.json").read_text())
    assert [p["op_id"] for p in new["points"]] == [p["op_id"] for p in old["points"]]
    for a, b in zip(new["points"], old["points"], strict=True):
        for k, v in b["settings"].items():
            assert a["settings"][k] == pytest.approx(v, rel=1e-6, abs=1e-6)
    ref = load_file(small_run.directory / "calibration.dcm")
    got = load_file(work / "calibration.dcm")
    for name in ref.names():
        np.testing.assert_allclose(got[name].value, ref[name].value, rtol=1e-6, atol=1e-6)
    for m_new, m_old in zip(s["models"], small_run.summary["models"], strict=True):
        assert m_new["response"] == m_old["response"]
        assert m_new["loo_rmse"] == pytest.approx(m_old["loo_rmse"], rel=1e-6)
    for run, vals in small_run.summary["validate"].items():
        for k, v in vals.items():
            assert s["validate"][run][k] == pytest.approx(v, rel=1e-6), (run, k)


# --- refusals --------------------------------------------------------------------------------
def _one_line_error(proc) -> str:
    err = proc.stderr.strip()
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert err and "\n" not in err, err
    assert "Traceback" not in err
    return err


def test_export_refuses_a_result_of_another_campaign(small_run, tmp_path, calibrate_cli):
    out = tmp_path / "cal.dcm"
    other = example_path("reference")
    proc = calibrate_cli(
        [
            "export",
            str(small_run.directory / "result"),
            "--format",
            "dcm",
            "-o",
            str(out),
            "--campaign",
            str(other),
        ]
    )
    err = _one_line_error(proc)
    assert "another campaign" in err and "small" in err
    assert not out.exists() and not list(tmp_path.iterdir())
    # the right campaign is accepted
    assert (
        main(
            [
                "export",
                str(small_run.directory / "result"),
                "-o",
                str(out),
                "--campaign",
                str(small_run.campaign),
            ]
        )
        == 0
    )
    got, ref = load_file(out), load_file(small_run.directory / "calibration.dcm")
    assert got.names() == ref.names()
    assert all(got[n].equals(ref[n]) for n in ref.names())


def _foreign_result(small_run, where: Path) -> Path:
    """A copy of the result directory claiming to belong to the reference campaign."""
    other = load_campaign(example_path("reference"))
    res = where / "foreign_result"
    shutil.copytree(small_run.directory / "result", res)
    doc = _result(small_run)
    doc.update(campaign=other.campaign.name, campaign_hash=other.source_hash)
    (res / "result.json").write_text(json.dumps(doc), encoding="utf-8")
    cal = json.loads((res / "calibration.json").read_text(encoding="utf-8"))
    cal["provenance"].update(campaign=other.campaign.name, campaign_hash=other.source_hash)
    (res / "calibration.json").write_text(json.dumps(cal), encoding="utf-8")
    return res


def test_report_and_export_refuse_a_foreign_result(small_run, tmp_path, calibrate_cli, capsys):
    res = _foreign_result(small_run, tmp_path)
    out = tmp_path / "report"
    proc = calibrate_cli(
        [
            "report",
            "--store",
            str(small_run.directory / "store.db"),
            "--result",
            str(res),
            "-o",
            str(out),
        ]
    )
    err = _one_line_error(proc)
    assert "another campaign" in err
    assert not out.exists()
    target = tmp_path / "x.cdfx"
    assert main(["export", str(res), "-o", str(target), "--campaign", str(small_run.campaign)]) == 2
    err = capsys.readouterr().err
    assert "another campaign" in err and "reference" in err
    assert not target.exists()


BAD_CAMPAIGNS = [
    ("low = -1.0\nhigh = 9.0", "low = 9.0\nhigh = -1.0", "factors.soi_deg: low (9.0) must be"),
    ("points = 12", "points = 'many'", "design.points"),
    ("seed = 7", "seed = 7\nnmae = 'typo'", "campaign.nmae"),
    ('objective = "fuel_kg_h"', 'objective = "fuel"', "'fuel' is not among responses"),
]


@pytest.mark.parametrize(
    "old,new,key", BAD_CAMPAIGNS, ids=["low>high", "type", "unknown-key", "objective"]
)
def test_run_refuses_a_bad_campaign_and_writes_nothing(tmp_path, capsys, old, new, key):
    text = example_path("small").read_text(encoding="utf-8")
    assert old in text
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace(old, new), encoding="utf-8")
    out = tmp_path / "out"
    assert main(["run", str(bad), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and key in err and "bad.toml" in err, err
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


def test_run_lists_every_problem_of_a_campaign(tmp_path, capsys):
    text = example_path("small").read_text(encoding="utf-8")
    bad = tmp_path / "bad.toml"
    bad.write_text(
        text.replace('signals = ["fuel_kg_h"', 'signals = ["fuel_kgh"'), encoding="utf-8"
    )
    assert main(["run", str(bad), "-o", str(tmp_path / "out")]) == 2
    head, *problems = capsys.readouterr().err.strip().splitlines()
    assert "bad.toml" in head and f"{len(problems)} problems" in head
    assert any("unknown signal 'fuel_kgh'" in p for p in problems)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


def test_run_bad_campaign_exit_code_in_a_subprocess(tmp_path, calibrate_cli):
    bad = tmp_path / "bad.toml"
    bad.write_text("[campaign\nname = 'x'\n", encoding="utf-8")  # not TOML
    out = tmp_path / "out"
    err = _one_line_error(calibrate_cli(["run", str(bad), "-o", str(out)], cwd=tmp_path))
    assert "bad.toml" in err
    missing = _one_line_error(
        calibrate_cli(["run", str(tmp_path / "nope.toml"), "-o", str(out)], cwd=tmp_path)
    )
    assert "nope.toml" in missing
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


def test_demo_help_and_unknown_example(tmp_path, calibrate_cli):
    proc = calibrate_cli(["demo", "--help"])
    assert proc.returncode == 0, proc.stderr
    assert "DIR" in proc.stdout and "--example" in proc.stdout and "--limit-points" in proc.stdout
    target = tmp_path / "d"
    err = _one_line_error(calibrate_cli(["demo", str(target), "--example", "nope"], cwd=tmp_path))
    assert "nope" in err and "reference" in err and "small" in err
    assert not target.exists()
