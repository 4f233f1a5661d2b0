"""``calibrate export``: result directory or calibration file -> DCM / CDFX / CSV / JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calibrate.cli import main
from plant.ecu.caldata import Axis, CalibrationData
from plant.ecu.formats import dump_file, load_file

HASH = "ab" * 32


def _cal(with_boolean: bool = False) -> CalibrationData:
    cal = CalibrationData(functions={"InjTiming": ("1.0", "Injection timing")})
    speeds, loads = np.array([1000.0, 2000.0, 3000.0]), np.array([50.0, 150.0])
    cal.add(
        CalibrationData.map_label(
            "SOI_Main_KF",
            Axis(speeds, "rpm", "speed_rpm"),
            Axis(loads, "Nm", "torque_nm"),
            [[2.0, 3.5, 5.0], [1.0, 2.5, 4.0]],
            unit="degCA",
            function="InjTiming",
        )
    )
    cal.add(CalibrationData.value_label("EGR_Enable", 1.0, "-"))
    if with_boolean:
        cal.add(CalibrationData.boolean_label("DPF_Active", True))
    return cal


def _result(
    tmp_path: Path,
    *,
    campaign: str = "demo",
    campaign_hash: str = HASH,
    cal: CalibrationData | None = None,
    name: str = "result",
) -> Path:
    d = tmp_path / name
    d.mkdir()
    dump_file(cal if cal is not None else _cal(), d / "calibration.json")
    (d / "result.json").write_text(
        json.dumps({"campaign": campaign, "campaign_hash": campaign_hash, "model_hash": "cd" * 32})
    )
    return d


@pytest.mark.parametrize(
    ("fmt", "suffix"), [("dcm", ".dcm"), ("cdfx", ".cdfx"), ("csv", ".csv"), ("json", ".json")]
)
def test_export_each_format_round_trips(
    tmp_path: Path, capsys: pytest.CaptureFixture, fmt: str, suffix: str
) -> None:
    res = _result(tmp_path)
    out = tmp_path / f"cal{suffix}"
    assert main(["export", str(res), "--format", fmt, "-o", str(out)]) == 0
    assert f"wrote {out} ({fmt}, 2 labels: 1 map, 1 value)" in capsys.readouterr().out
    back = load_file(out)
    want = _cal()
    assert [lab.equals(want[lab.name]) for lab in back] == [True, True]
    assert back.functions == want.functions
    assert back.provenance["campaign"] == "demo"
    assert back.provenance["campaign_hash"] == HASH
    assert back.provenance["model_hash"] == "cd" * 32
    assert back.provenance["tool"].startswith("hil-calibrate ")


def test_export_json_payload_and_format_from_suffix(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    res = _result(tmp_path)
    out = tmp_path / "cal.cdfx"
    assert main(["export", str(res), "-o", str(out), "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["format"] == "cdfx" and payload["labels"] == 2
    assert payload["kinds"] == {"map": 1, "value": 1}
    assert payload["campaign"] == "demo"
    assert "<CATEGORY>CDF20</CATEGORY>" in out.read_text()


def test_export_converts_a_calibration_file(tmp_path: Path) -> None:
    src = tmp_path / "in.dcm"
    dump_file(_cal(), src)
    out = tmp_path / "out.csv"
    assert main(["export", str(src), "-o", str(out)]) == 0
    assert load_file(out)["SOI_Main_KF"].equals(_cal()["SOI_Main_KF"])


def _fails(argv: list[str], capsys: pytest.CaptureFixture) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("calibrate export: error: ") and "\n" not in err
    return err


def test_missing_result(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    err = _fails(["export", str(tmp_path / "nope"), "-o", str(tmp_path / "a.dcm")], capsys)
    assert "does not exist" in err


def test_foreign_directory(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "notes.txt").write_text("hello")
    err = _fails(["export", str(tmp_path), "-o", str(tmp_path / "a.dcm")], capsys)
    assert "not an optimisation result directory" in err and "result.json" in err


def test_result_json_without_campaign_hash(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    res = _result(tmp_path)
    (res / "result.json").write_text(json.dumps({"campaign": "demo"}))
    err = _fails(["export", str(res), "-o", str(tmp_path / "a.dcm")], capsys)
    assert "missing campaign_hash" in err


def test_result_of_another_campaign(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from calibrate.campaign import example_path
    from calibrate.campaign import load_file as load_campaign

    camp = load_campaign(example_path())
    good = _result(
        tmp_path, campaign=camp.campaign.name, campaign_hash=camp.source_hash, name="good"
    )
    out = tmp_path / "a.dcm"
    assert main(["export", str(good), "--campaign", str(example_path()), "-o", str(out)]) == 0
    capsys.readouterr()
    other = _result(tmp_path, campaign=camp.campaign.name, campaign_hash="00" * 32, name="other")
    err = _fails(
        ["export", str(other), "--campaign", str(example_path()), "-o", str(tmp_path / "b.dcm")],
        capsys,
    )
    assert "belongs to another campaign" in err and "campaign_hash" in err
    assert not (tmp_path / "b.dcm").exists()


def test_mixed_result_directory(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    cal = _cal()
    cal.set_provenance("campaign", "other")
    res = _result(tmp_path, cal=cal)
    err = _fails(["export", str(res), "-o", str(tmp_path / "a.dcm")], capsys)
    assert "mixed result directory" in err


def test_format_that_cannot_carry_a_kind(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    res = _result(tmp_path, cal=_cal(with_boolean=True))
    out = tmp_path / "a.dcm"
    out.write_text("* written by hil-calibrate: previous")  # ours, so it may be replaced
    err = _fails(["export", str(res), "-o", str(out)], capsys)
    assert "'DPF_Active' of kind 'boolean'" in err
    assert out.read_text() == "* written by hil-calibrate: previous"  # untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.dcm", "result"]


def test_malformed_calibration_json(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    res = _result(tmp_path)
    (res / "calibration.json").write_text(
        '{"format": "hil-calibrate/caldata", "version": 1,'
        ' "labels": [{"name": "A", "kind": "map", '
        '"value": 1}]}'
    )
    err = _fails(["export", str(res), "-o", str(tmp_path / "a.dcm")], capsys)
    assert "calibration.json" in err and "$.labels[0](A)" in err


def test_format_suffix_mismatch(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    res = _result(tmp_path)
    err = _fails(["export", str(res), "--format", "dcm", "-o", str(tmp_path / "a.cdfx")], capsys)
    assert "--format: format 'dcm' does not match" in err and "a.cdfx" in err


def test_exit_code_through_console_entry(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "calibrate",
            "export",
            str(tmp_path / "x"),
            "-o",
            str(tmp_path / "a.dcm"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "does not exist" in proc.stderr


def test_truncated_cdfx_input(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    src = tmp_path / "full.cdfx"
    dump_file(_cal(), src)
    text = src.read_text()
    cut = tmp_path / "cut.cdfx"
    cut.write_text(text[: text.index("<VG>") + 20])
    err = _fails(["export", str(cut), "-o", str(tmp_path / "out.json")], capsys)
    assert "cut.cdfx" in err and "not well-formed" in err
    assert "/SW-INSTANCE[1]/" in err
    assert not (tmp_path / "out.json").exists()


def test_dcm_map_value_count_mismatch(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    src = tmp_path / "bad.dcm"
    src.write_text(
        "KONSERVIERUNG_FORMAT 2.0\n\nKENNFELD M 3 2\n  ST/X 1 2 3\n  ST/Y 10\n"
        "  WERT 1 2 3\n  ST/Y 20\n  WERT 4 5\nEND\n"
    )
    err = _fails(["export", str(src), "-o", str(tmp_path / "out.cdfx")], capsys)
    assert "bad.dcm, line 7" in err and "has 2 values, header says nx = 3" in err


def test_model_hash_from_models_directory(tmp_path: Path) -> None:
    from calibrate.exporting import load_result, models_hash

    res = tmp_path / "r"
    res.mkdir()
    dump_file(_cal(), res / "calibration.json")
    (res / "result.json").write_text(json.dumps({"campaign": "demo", "campaign_hash": HASH}))
    (res / "models").mkdir()
    (res / "models" / "nox_g_h.json").write_text('{"kind": "gp"}')
    (res / "models" / "fuel_kg_h.json").write_text('{"kind": "poly"}')
    cal, meta = load_result(res)
    assert meta["campaign"] == "demo"
    h = cal.provenance["model_hash"]
    assert len(h) == 64 and h == models_hash(res / "models")
    assert cal.provenance["exported_by"].startswith("hil-calibrate ")
    # a different model gives a different hash; the location does not matter
    other = tmp_path / "copy"
    other.mkdir()
    (other / "nox_g_h.json").write_text('{"kind": "gp"}')
    (other / "fuel_kg_h.json").write_text('{"kind": "poly"}')
    assert models_hash(other) == h
    (other / "fuel_kg_h.json").write_text('{"kind": "poly2"}')
    assert models_hash(other) != h
