"""Transient DoE studies: the aviation diesel's idle gains against a load step."""

from __future__ import annotations

import json
from pathlib import Path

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
