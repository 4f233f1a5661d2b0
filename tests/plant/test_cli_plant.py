"""``calibrate plant simulate`` and ``calibrate plant steady``: output, --json, exit codes."""

from __future__ import annotations

import json
import subprocess
import sys

import pandas as pd
import pytest

from calibrate.cli import main


def test_steady_prints_every_signal_with_units(capsys):
    assert main(["plant", "steady", "--speed-rpm", "2000", "--torque-nm", "150"]) == 0
    out = capsys.readouterr().out
    for token in (
        "torque_nm",
        "150",
        "Nm",
        "bsfc_g_kwh",
        "g/kWh",
        "nox_g_h",
        "t_exh_c",
        "degC",
        "lambda",
        "p_boost_bar",
    ):
        assert token in out


def test_steady_json(capsys):
    assert (
        main(
            [
                "plant",
                "steady",
                "--speed-rpm",
                "1500",
                "--fuel-mg",
                "20",
                "--egr-pct",
                "150",
                "--json",
            ]
        )
        == 0
    )
    d = json.loads(capsys.readouterr().out)
    assert d["speed_rpm"] == 1500.0 and d["fuel_mg"] == pytest.approx(20.0)
    assert "egr_pct" in d["clamped"]
    assert d["torque_nm"] > 0


@pytest.mark.parametrize(
    "argv",
    [
        ["plant", "steady", "--speed-rpm", "2000", "--torque-nm", "5000"],  # unreachable
        ["plant", "steady", "--speed-rpm", "nan", "--torque-nm", "100"],  # NaN
        ["plant", "steady", "--speed-rpm", "2000", "--torque-nm", "100", "--model", "x"],
        ["plant", "simulate", "--cycle", "ftp75"],
        ["plant", "simulate", "--model", "v8"],
        ["plant", "simulate", "--out", "trace.xlsx"],
        ["plant", "simulate", "--record-hz", "3"],
        ["plant", "simulate", "--start-temp-c", "nan"],
        ["plant", "simulate", "--start-temp-c", "400"],
        [
            "plant",
            "simulate",
            "--model",
            "turbojet",
            "--scenario",
            "pla-step",
            "--start-temp-c",
            "20",
        ],
    ],
)
def test_bad_input_exits_2_with_one_line(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error" in err[0]


def test_unknown_cycle_lists_valid(capsys):
    main(["plant", "simulate", "--cycle", "ftp75"])
    err = capsys.readouterr().err
    assert "nedc" in err and "wltc3b" in err


@pytest.mark.slow
def test_simulate_nedc_json_and_csv(tmp_path, capsys):
    out = tmp_path / "nedc.csv"
    assert (
        main(
            [
                "plant",
                "simulate",
                "--cycle",
                "nedc",
                "--json",
                "--out",
                str(out),
                "--record-hz",
                "2",
            ]
        )
        == 0
    )
    d = json.loads(capsys.readouterr().out)
    for k in (
        "fuel_l_100km",
        "co2_g_km",
        "nox_mg_km",
        "soot_mg_km",
        "t_exh_max_c",
        "tracking",
        "wall_s",
    ):
        assert isinstance(d[k], float)
    assert d["tracking"] >= 0.98
    tr = pd.read_csv(out)
    assert len(tr) == 2358 and "vehicle_kmh" in tr.columns
    assert not list(tmp_path.glob(".*tmp"))  # atomic write left no temp file


@pytest.mark.slow
def test_simulate_text_summary_subprocess(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "calibrate",
            "plant",
            "simulate",
            "--cycle",
            "nedc",
            "--record-hz",
            "1",
            "--out",
            str(tmp_path / "t.parquet"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    for token in ("NEDC", "L/100 km", "g/km", "mg/km", "degC", "tracking", "wall time"):
        assert token in r.stdout
    assert "it/s" not in r.stderr  # no progress bar when stderr is not a terminal
    assert len(pd.read_parquet(tmp_path / "t.parquet")) == 1179
