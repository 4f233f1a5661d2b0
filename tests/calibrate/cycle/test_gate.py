"""The cycle gate and validation rounds end to end on the small campaign (embedded plant)."""

from __future__ import annotations

import json

import pytest

from calibrate.campaign import example_path
from calibrate.cli import main

pytestmark = pytest.mark.slow

SMALL = example_path("small").read_text()


def _write(tmp_path, extra: str, **replace: str):
    text = SMALL
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    p = tmp_path / "camp.toml"
    p.write_text(text + "\n" + extra)
    return p


def test_unreachable_targets_exit_3_and_export_nothing_as_final(tmp_path, capsys):
    camp = _write(
        tmp_path,
        '[targets]\nnox_mg_km = { max = "0.05 * start" }\n',
        **{"[optimisation]\n": "[optimisation]\ngate_rounds = 2\n"},
    )
    out = tmp_path / "run"
    rc = main(["run", str(camp), "-o", str(out), "--json", "--no-progress"])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 3
    assert summary["accepted"] is False and summary["complete"] is True
    checks = summary["cycle"]["checks"]
    nox = next(c for c in checks if c["figure"] == "nox_mg_km")
    assert not nox["met"] and nox["max"] == pytest.approx(0.05 * nox["start"])
    assert len(summary["cycle"]["rounds"]) <= 2
    # nothing exported under the final names; the best candidate kept, marked rejected
    assert not (out / "calibration.dcm").exists() and not (out / "calibration.cdfx").exists()
    assert not (out / "result").exists()
    assert (out / "rejected" / "calibration.rejected.dcm").is_file()
    doc = json.loads((out / "cycle.json").read_text())
    assert doc["accepted"] is False


def test_optimise_validate_measures_the_optimum_on_the_bench(tmp_path, capsys):
    camp = _write(tmp_path, "")
    store = tmp_path / "s.db"
    assert main(["bench", "run", str(camp), "--store", str(store), "--no-progress"]) == 0
    capsys.readouterr()
    res = tmp_path / "res"
    rc = main(
        [
            "optimise",
            "--store",
            str(store),
            str(camp),
            "-o",
            str(res),
            "--validate",
            "1",
            "--no-pareto",
            "--json",
        ]
    )
    assert rc == 0
    doc = json.loads((res / "result.json").read_text())
    rounds = doc["validation"]
    assert rounds[0]["measured"], "round 0 measured on the bench"
    assert rounds[0]["points_used"] == 24
    # the measurement went to its own store beside the campaign's
    assert list(tmp_path.glob("validation-0-*.db"))
    with pytest.raises(SystemExit):
        main(["optimise", "--store", str(store), str(camp), "--validate", "x"])
