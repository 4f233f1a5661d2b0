"""Transient DoE studies: the aviation diesel's idle gains against a load step."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from calibrate.cli import main
from calibrate.transient import load_file, loads, run_study
from plant.ecu.formats import load_file as load_cal
from plant.errors import ConfigError, OptimisationError
from plant.family import get_plant

EXAMPLE = (
    Path(__file__).parents[2] / "calibrate" / "examples" / "transient" / "aero-idle-gains.toml"
)


def _small(points: int = 12, kind: str = "gp") -> str:
    text = EXAMPLE.read_text()
    text = text.replace("points = 30", f"points = {points}")
    return text.replace('kind = "gp"', f'kind = "{kind}"\norder = 2' if kind == "poly" else "")


@pytest.fixture(scope="module")
def aero():
    return get_plant("aero-diesel")


def test_example_study_finds_verifies_and_exports_the_gains(aero, tmp_path):
    study = loads(_small(points=20), source=str(EXAMPLE))
    res = run_study(study, aero, out_dir=tmp_path)
    assert len(res.points) == 20 and set(res.quality) == {"dip_rpm", "settle_s", "overshoot_rpm"}
    for name, f in study.factors.items():
        assert f.low <= res.best[name] <= f.high
    assert res.verified
    assert res.measured["settle_s"] <= 0.6 and res.measured["dip_rpm"] <= 30.0
    assert res.quality["dip_rpm"]["r2_cv"] > 0.5  # the dip is a smooth response of the gains
    cal = load_cal(res.label_file)
    assert {n: cal.value(n) for n in cal.names()} == pytest.approx(
        {
            "AeroIdle_Kp": res.best["idle_kp"],
            "AeroIdle_Ki": res.best["idle_ki"],
            "AeroIdle_Kd": res.best["idle_kd"],
        }
    )
    # the exported labels drive the plant's ECU
    tuned = get_plant("aero-diesel", calibration=res.label_file)
    assert tuned.get(["idle_kp"])["idle_kp"] == pytest.approx(res.best["idle_kp"])
    assert (tmp_path / "points.csv").read_text().startswith("idle_kp,idle_ki,idle_kd")


@pytest.mark.parametrize(
    ("old", "new", "error", "match"),
    [
        ("[factors.idle_kd]", "[factors.speed_rpm]", ConfigError, "not an input"),
        ('check = "speed dip"', 'check = "dip"', ConfigError, "has no check 'dip'"),
        ('minimise = "overshoot_rpm"', 'minimise = "noise_db"', ConfigError, "not a response"),
        ("high = 1.5", "high = 9.0", ConfigError, "outside the input's range"),
        ("low = 0.1\nhigh = 1.0", "low = 1.0\nhigh = 0.1", ConfigError, "must be below high"),
        ("max = 0.6", "max = -1.0", OptimisationError, "no candidate meets"),
    ],
)
def test_bad_studies(aero, old, new, error, match):
    text = _small(points=8)
    assert old in text
    with pytest.raises(error, match=match):
        run_study(loads(text.replace(old, new, 1), source=str(EXAMPLE)), aero)


def test_cli_transient(tmp_path, capsys):
    f = tmp_path / "study.toml"
    f.write_text(
        _small(points=10).replace('scenario = "idle-load-step"', 'scenario = "idle-load-step"')
    )
    rc = main(["transient", str(f), "--out", str(tmp_path / "out"), "--json"])
    payload = json.loads(capsys.readouterr().out)
    assert rc == (0 if payload["verified"] else 3)
    assert payload["points"] == 10 and Path(payload["label_file"]).is_file()
    bad = tmp_path / "bad.toml"
    bad.write_text("[study]\nname = 'x'\n")
    assert main(["transient", str(bad)]) == 2
    assert "problem" in capsys.readouterr().err
    assert load_file(EXAMPLE).design.points == 30


# --- calibrate run: the transient campaign through the bench ----------------------------------
def _campaign(tmp_path: Path, points: int = 8) -> Path:
    text = EXAMPLE.read_text().replace("points = 30", f"points = {points}")
    text = text.replace('kind = "gp"\n', 'kind = "poly"\norder = 1\n')
    text = text.replace('transforms = { settle_s = "log" }', "")
    # the well-damped corner of the gains (an oscillating idle is a different start for a
    # gain set switched on at t = 0 than for one the ECU ran from the start), a plane
    # through 8 points, bounds without a model-sigma margin, a looser settling target
    for a, b in (("0.1\nhigh = 1.0", "0.3\nhigh = 0.8"), ("0.1\nhigh = 1.5", "0.3\nhigh = 1.0")):
        text = text.replace(f"low = {a}", f"low = {b}", 1)
    text = text.replace("low = 0.0\nhigh = 0.04", "low = 0.01\nhigh = 0.04")
    text = text.replace("max = 0.6 }", "max = 1.2 }").replace(
        "[optimisation]\n", "[optimisation]\nsigma_margin = 0.0\n"
    )
    f = tmp_path / "idle.toml"
    f.write_text(text)
    return f


def test_calibrate_run_measures_the_transient_campaign_on_the_served_plant(tmp_path, capsys):
    camp, out = _campaign(tmp_path), tmp_path / "run"
    # part of the plan in process (same plant, same link protocol), then resumed on the
    # embedded plant server over UDP
    rc = main(["run", str(camp), "-o", str(out), "--plant", "inproc", "--limit-points", "3"])
    first = capsys.readouterr()
    assert rc == 0 and "incomplete: re-run" in first.out
    assert "[bench]" in first.err and not (out / "result").exists()
    rc = main(["run", str(camp), "-o", str(out), "--json"])
    s = json.loads(capsys.readouterr().out)
    assert rc == (0 if s["verified"] else 3)
    assert s["kind"] == "transient" and s["complete"] and s["bench"]["ran"] == 5
    assert s["bench"]["plant"].startswith("udp://127.0.0.1:")
    assert s["bench"]["counts"]["pending"] == 0 and s["plan"]["n_points"] == 8
    # every point's trace is in the store, and the fit's responses are computed from it
    from bench.store import Store

    with Store.open(out / "store.db", readonly=True) as st:
        assert len(st.traced_points()) == 8
        meas = st.measurements().set_index("point_id")
    pts = pd.read_csv(out / "points.csv").set_index("point_id")
    stable = pts.index[pts["stable"]]
    assert len(stable) >= 4
    for r in ("dip_rpm", "settle_s", "overshoot_rpm"):
        assert pts.loc[stable, r].to_numpy() == pytest.approx(
            meas.loc[stable, r].to_numpy(), rel=1e-5
        )
    # the models are saved and predict the measured responses
    from calibrate.models.persist import load_model

    X = pts.loc[stable, ["idle_kp", "idle_ki", "idle_kd"]].to_numpy()
    dip = load_model(out / "models" / "dip_rpm").predict(X)
    assert np.corrcoef(dip, pts.loc[stable, "dip_rpm"])[0, 1] > 0.8
    # the exported labels are the chosen setting, and the plant's ECU runs them
    best = s["optimise"]["best"]
    cal = load_cal(s["labels"])
    assert cal.value("AeroIdle_Kp") == pytest.approx(best["idle_kp"])
    v = json.loads((out / "validation.json").read_text())
    assert v["new"]["gains"]["idle_ki"] == pytest.approx(best["idle_ki"])
    assert v["baseline"]["gains"] == {"idle_kp": 0.3, "idle_ki": 0.5, "idle_kd": 0.015}
    # the bench's confirmation run and the ECU loading the labels see the same manoeuvre
    for r, val in s["optimise"]["measured"].items():
        assert v["new"]["responses"][r] == pytest.approx(val, rel=0.05, abs=0.05)
    # nothing left to run: the same command redoes only the stages after the bench
    rc = main(["run", str(camp), "-o", str(out), "--json", "--plant", "inproc"])
    again = json.loads(capsys.readouterr().out)
    assert again["bench"]["ran"] == 0 and again["optimise"]["best"] == best


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        ('address = "embedded"', 'address = "tcp://x"', "address must be"),
        ('signal = "speed_rpm"\nkind = "max"', 'signal = "speed_rpm"', "both signal and kind"),
        ('kind = "max"', 'kind = "median"', "kind 'median' is not one of"),
        ('signal = "speed_rpm"\nkind', 'signal = "speed_rmp"\nkind', "not a signal of"),
        ("max_retries = 2", "max_retries = -1", "bench.max_retries"),
        ('infeasible\nsignal = "speed_rpm"', 'infeasible\nsignal = "idle_kp"', "not an output"),
    ],
)
def test_bad_transient_campaigns_exit_2_writing_nothing(tmp_path, capsys, old, new, match):
    camp = _campaign(tmp_path)
    text = camp.read_text()
    assert old in text
    camp.write_text(text.replace(old, new, 1))
    assert main(["run", str(camp), "-o", str(tmp_path / "run")]) == 2
    assert match in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_transient_campaign_refuses_a_cluster(tmp_path, capsys):
    assert main(["run", str(_campaign(tmp_path)), "--workers", "2"]) == 2
    assert "one plant" in capsys.readouterr().err
