"""Drive-cycle validation: exceedance accounting, the comparison, the CLI end to end."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from calibrate.cli import main
from calibrate.validation import (
    LimitLevel,
    campaign_limits,
    exceedances,
    plant_limits,
    plot_traces,
    validate,
)
from plant.ecu.caldata import CalibrationData
from plant.errors import ConfigError, UnknownNameError


def _trace(t_exh: list[float], lam: list[float] | None = None) -> pd.DataFrame:
    n = len(t_exh)
    return pd.DataFrame(
        {
            "time_s": np.arange(n) * 0.1,
            "t_exh_c": t_exh,
            "lambda": lam if lam is not None else [3.0] * n,
            "pcp_bar": [50.0] * n,
            "turbo_krpm": [20.0] * n,
            "vehicle_kmh": np.linspace(0, 50, n),
            "speed_demand_kmh": np.linspace(0, 50, n),
        }
    )


def test_exceedance_time_episodes_worst_first() -> None:
    tr = _trace([700, 830, 850, 700, 700, 825, 700, 700])
    (e,) = exceedances(tr, [LimitLevel("t_exh_c", "plant", "high", 820.0)])
    assert e.time_s == pytest.approx(0.3)  # three samples of 0.1 s
    assert e.episodes == 2 and e.worst == 850.0 and e.first_s == pytest.approx(0.1)
    (low,) = exceedances(
        _trace([1] * 5, [3, 1.1, 1.0, 3, 3]), [LimitLevel("lambda", "plant", "low", 1.2)]
    )
    assert (low.episodes, low.worst) == (1, 1.0)
    assert low.time_s == pytest.approx(0.2)
    (none,) = exceedances(tr, [LimitLevel("t_exh_c", "warn", "high", 900.0)])
    assert (none.time_s, none.episodes, none.first_s) == (0.0, 0, None)


def test_exceedance_last_sample_counts_and_unknown_channel() -> None:
    (e,) = exceedances(_trace([700, 700, 900]), [LimitLevel("t_exh_c", "hard", "high", 800)])
    assert e.time_s == pytest.approx(0.1)
    with pytest.raises(ConfigError, match="no such channel"):
        exceedances(_trace([1.0]), [LimitLevel("nox_ppm", "hard", "high", 1.0)])


def test_plant_and_campaign_limits() -> None:
    lims = {li.key: li.threshold for li in plant_limits("pc-2.0")}
    assert lims == {
        "t_exh_c:plant_high": 820.0,
        "pcp_bar:plant_high": 190.0,
        "turbo_krpm:plant_high": 230.0,
        "lambda:plant_low": 1.2,
    }
    with pytest.raises(UnknownNameError):
        plant_limits("v8")
    camp = [
        SimpleNamespace(
            signal="t_exh_c",
            warn_high=700.0,
            soft_high=750.0,
            hard_high=None,
            warn_low=None,
            soft_low=None,
            hard_low=None,
        )
    ]
    assert [li.key for li in campaign_limits(camp)] == ["t_exh_c:warn_high", "t_exh_c:soft_high"]


def _fake_simulate(cycle: str, model: str, *, calibration: object, seed: int) -> object:
    """Hot exhaust for the 'new' calibration (identified by a label), cool otherwise."""
    hot = calibration is not None and "Hot" in calibration
    tr = _trace([700, 850, 860, 700] if hot else [700, 700, 700, 700])
    return SimpleNamespace(
        trace=tr,
        summary={
            "fuel_l_100km": 5.0 if hot else 4.0,
            "co2_g_km": 130.0,
            "nox_mg_km": 100.0,
            "soot_mg_km": 10.0,
            "t_exh_max_c": 860.0,
            "tracking": 1.0,
        },
    )


def test_validate_side_by_side_with_fake_simulation(tmp_path: Path) -> None:
    new = CalibrationData([CalibrationData.value_label("Hot", 1.0)])
    camp = [
        SimpleNamespace(
            signal="t_exh_c",
            warn_high=800.0,
            soft_high=None,
            hard_high=None,
            warn_low=None,
            soft_low=None,
            hard_low=None,
        )
    ]
    rep = validate(new, cycle="nedc", limits=camp, simulate=_fake_simulate)
    assert [r.name for r in rep.runs] == ["new", "baseline"]
    assert rep.run("baseline").source == "plant baseline"
    assert rep.deltas()["fuel_l_100km"] == {"abs": 1.0, "rel_pct": 25.0}
    keys = [li.key for li in rep.limits]
    i = keys.index("t_exh_c:warn_high")
    assert rep.run("new").exceedances[i].time_s == pytest.approx(0.2)
    assert rep.run("baseline").exceedances[i].time_s == 0.0
    text = rep.table()
    assert "t_exh_c > 800 (warn)" in text and "+25.0%" in text
    doc = json.loads(json.dumps(rep.as_dict(), allow_nan=False))
    assert doc["runs"][0]["exceedances"][i]["episodes"] == 1
    files = plot_traces(rep, tmp_path / "plots")
    assert [f.name for f in files] == ["traces.png", "summary.png"]
    assert all(f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for f in files)


def test_validate_bad_input(tmp_path: Path) -> None:
    with pytest.raises(UnknownNameError, match="unknown drive cycle 'ftp75'"):
        validate(CalibrationData(), cycle="ftp75", simulate=_fake_simulate)
    with pytest.raises(FileNotFoundError, match="baseline calibration"):
        validate(CalibrationData(), baseline=tmp_path / "none.dcm", simulate=_fake_simulate)


@pytest.mark.slow
def test_cli_validate_nedc_advanced_timing_trades_soot_for_nox(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """End to end on the real plant: 3 degCA more advance raises NOx and lowers soot."""
    from plant.ecu.ecu import baseline_calibration
    from plant.ecu.formats import dump_file
    from plant.ecu.labels import to_caldata

    base = to_caldata(baseline_calibration("pc-2.0"))
    soi = base.map("SOI_Main_KF")
    new = CalibrationData(
        [
            CalibrationData.map_label(
                "SOI_Main_KF", soi.x, soi.y, np.asarray(soi.value) + 3.0, unit=soi.unit
            )
        ]
    )
    dump_file(new, tmp_path / "new.dcm")
    dump_file(base, tmp_path / "base.cdfx")
    rc = main(
        [
            "validate",
            "--cal",
            str(tmp_path / "new.dcm"),
            "--baseline",
            str(tmp_path / "base.cdfx"),
            "--cycle",
            "nedc",
            "--json",
            "--plot",
            str(tmp_path / "plots"),
        ]
    )
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    new_s, base_s = doc["runs"][0]["summary"], doc["runs"][1]["summary"]
    assert doc["cycle"] == "nedc" and doc["runs"][1]["source"].endswith("base.cdfx")
    assert new_s["nox_mg_km"] > 1.1 * base_s["nox_mg_km"]
    assert new_s["soot_mg_km"] < 0.9 * base_s["soot_mg_km"]
    assert 3.0 < base_s["fuel_l_100km"] < 8.0
    assert abs(new_s["fuel_l_100km"] - base_s["fuel_l_100km"]) < 0.5
    assert {e["key"] for e in doc["runs"][0]["exceedances"]} >= {"t_exh_c:plant_high"}
    assert (tmp_path / "plots" / "traces.png").stat().st_size > 10_000


def test_cli_validate_missing_calibration(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["validate", "--cal", str(tmp_path / "x.dcm"), "--cycle", "nedc"]) == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and err.count("\n") == 1


CAMPAIGN = """
[campaign]
name = "valtest"
seed = 1

[factors.soi_deg]
low = -2.0
high = 10.0

[[limits]]
signal = "t_exh_c"
warn_high = 800.0

[validate]
cycle = "nedc"
baseline = "cals/base.dcm"
"""


def test_cli_campaign_supplies_cycle_baseline_and_limits(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    import plant.simulation

    seen: list[tuple[str, str, list[str]]] = []

    def fake(cycle: str, model: str, *, calibration: object, seed: int) -> object:
        seen.append((cycle, model, calibration.names()))
        return _fake_simulate(cycle, model, calibration=calibration, seed=seed)

    monkeypatch.setattr(plant.simulation, "simulate_cycle", fake)
    from plant.ecu.formats import dump_file

    (tmp_path / "cals").mkdir()
    dump_file(
        CalibrationData([CalibrationData.value_label("Cool", 1.0)]), tmp_path / "cals" / "base.dcm"
    )
    dump_file(CalibrationData([CalibrationData.value_label("Hot", 1.0)]), tmp_path / "new.json")
    (tmp_path / "camp.toml").write_text(CAMPAIGN)
    assert (
        main(
            [
                "validate",
                "--cal",
                str(tmp_path / "new.json"),
                "--campaign",
                str(tmp_path / "camp.toml"),
                "--json",
            ]
        )
        == 0
    )
    doc = json.loads(capsys.readouterr().out)
    assert seen == [("nedc", "pc-2.0", ["Hot"]), ("nedc", "pc-2.0", ["Cool"])]
    assert doc["runs"][1]["source"] == str(tmp_path / "cals" / "base.dcm")
    warn = [e for e in doc["runs"][0]["exceedances"] if e["key"] == "t_exh_c:warn_high"]
    assert warn and warn[0]["source"] == "campaign" and warn[0]["time_s"] == pytest.approx(0.2)


def test_report_save_and_load(tmp_path: Path) -> None:
    from calibrate.validation import load_report

    new = CalibrationData([CalibrationData.value_label("Hot", 1.0)])
    rep = validate(new, cycle="nedc", simulate=_fake_simulate)
    rep.runs[0].trace["t_exh_c"] = rep.runs[0].trace["t_exh_c"] + 1 / 3
    files = rep.save(tmp_path / "v")
    assert [f.name for f in files] == ["validation.json", "traces.csv.gz"]
    back = load_report(tmp_path / "v")
    assert back.as_dict() == rep.as_dict()
    for a, b in zip(back.runs, rep.runs, strict=True):
        pd.testing.assert_frame_equal(a.trace, b.trace, check_exact=True, check_dtype=False)
    assert back.table() == rep.table()


def test_cli_validate_accepts_result_directory(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    import plant.simulation
    from plant.ecu.formats import dump_file

    monkeypatch.setattr(plant.simulation, "simulate_cycle", _fake_simulate)
    res = tmp_path / "result"
    res.mkdir()
    dump_file(CalibrationData([CalibrationData.value_label("Hot", 1.0)]), res / "calibration.json")
    (res / "result.json").write_text(json.dumps({"campaign": "c", "campaign_hash": "ab"}))
    assert main(["validate", "--cal", str(res), "--cycle", "nedc", "-o", str(tmp_path / "v")]) == 0
    out = capsys.readouterr().out
    assert "nedc on pc-2.0" in out and "fuel [L/100 km]" in out and "+25.0%" in out
    assert (tmp_path / "v" / "validation.json").is_file()
