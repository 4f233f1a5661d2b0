"""Running the plant on calibration data and files (the loop a calibration tool closes)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibrate.cli import main
from plant.ecu.caldata import CalibrationData
from plant.ecu.ecu import baseline_calibration
from plant.ecu.formats import dump_file
from plant.ecu.labels import Map, to_caldata
from plant.errors import ConfigError
from plant.executive import Plant


def point(pl: Plant) -> dict[str, float]:
    pl.set_inputs(dyno_mode="speed", dyno_value=2000.0, torque_demand_nm=120.0)
    pl.step(8000)
    return pl.truth()


@pytest.fixture(scope="module")
def base_point():
    return point(Plant(noise=False))


@pytest.mark.parametrize("suffix", [".json", ".dcm", ".cdfx", ".csv"])
def test_retarded_timing_file_changes_the_engine(tmp_path, suffix, base_point):
    base = baseline_calibration("pc-2.0")
    soi = base.SOI_Main_KF
    late = base.replace(SOI_Main_KF=Map(soi.x, soi.y, soi.z - 3.0, name="SOI_Main_KF"))
    path = tmp_path / f"late{suffix}"
    dump_file(to_caldata(late), path)
    t = point(Plant(calibration=path, noise=False))
    assert t["soi_deg"] == pytest.approx(base_point["soi_deg"] - 3.0, abs=1e-6)
    assert t["nox_g_h"] < base_point["nox_g_h"]  # retard: less NOx
    assert t["torque_nm"] == pytest.approx(120.0, abs=2.0)  # torque structure unchanged


def test_partial_calibration_on_other_breakpoints_runs(base_point):
    """An optimiser's output holds only some maps, on the campaign's own breakpoints."""
    cd = CalibrationData()
    cd.add(
        CalibrationData.map_label(
            "EGR_Pos_KF",
            [1000, 2000, 3000],
            [0, 100, 200],
            np.zeros((3, 3)),
            unit="%",
            x_unit="rpm",
            y_unit="Nm",
        )
    )
    pl = Plant(calibration=cd, noise=False)
    t = point(pl)
    assert t["egr_pct"] == 0.0
    assert t["soi_deg"] == pytest.approx(base_point["soi_deg"])  # from the baseline
    with pytest.raises(ConfigError, match="none of the ECU"):
        Plant(calibration=CalibrationData([CalibrationData.value_label("Foo", 1.0)]))


def test_cli_simulate_with_cal_file(tmp_path, capsys):
    path = tmp_path / "base.json"
    dump_file(to_caldata(baseline_calibration("pc-2.0")), path)
    assert (
        main(
            [
                "plant",
                "simulate",
                "--cycle",
                "nedc",
                "--cal",
                str(path),
                "--json",
                "--record-hz",
                "1",
            ]
        )
        == 0
    )
    d = json.loads(capsys.readouterr().out)
    assert d["cal"] == str(path) and d["tracking"] >= 0.98
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert main(["plant", "simulate", "--cycle", "nedc", "--cal", str(bad)]) == 2
    assert (
        main(["plant", "simulate", "--cycle", "nedc", "--cal", str(tmp_path / "missing.dcm")]) == 2
    )
