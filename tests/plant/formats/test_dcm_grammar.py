"""DCM 2.0 constructs beyond the basic blocks: a file written by hand from the grammar.

Covers MODULKOPF, VARIANTENKODIERUNG, TEXTSTRING, verbal FESTWERT values, TEXT rows, text
axes (ST_TX/X, ST_TX/Y), decreasing axes, several functions per label, quoted and comma
separated VAR criteria, comments inside blocks, tabs, CRLF, the usual encodings, empty files
and partial import (skip_unsupported / --skip-unsupported).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from plant.ecu.caldata import Axis, CalibrationData
from plant.ecu.ecu import baseline_calibration
from plant.ecu.formats import UnsupportedContentError, dcm, load_file
from plant.ecu.labels import from_caldata, to_caldata
from plant.errors import ConfigError, FormatError

GRAMMAR = Path(__file__).parent / "data" / "grammar_2_0.dcm"


@pytest.fixture(scope="module")
def gram() -> CalibrationData:
    return load_file(GRAMMAR)


def test_file_level_blocks(gram: CalibrationData) -> None:
    assert gram.module_header == [
        ("Projekt", "HIL bench demo"),
        ("Autor", "Test Engineer"),
        ("", "free header text without a key"),
    ]
    assert gram.variant_criteria == {"Engine": ("D20", "D16"), "Market": ("EU", "US", "CN")}
    assert gram.functions["Monitor"] == ("", "")
    assert gram.kinds() == {"text": 1, "value": 3, "value_block": 2, "curve": 3, "map": 2}


def test_textstring_and_verbal_value(gram: CalibrationData) -> None:
    ident = gram["SW_Ident"]
    assert (ident.kind, ident.value, ident.function) == ("text", 'HIL-0815 build "7"', "Monitor")
    gear = gram["Gear_Default"]
    assert (gear.kind, gear.value, gear.is_text) == ("value", "Neutral", True)
    assert gear.functions == ("AirPath", "InjTiming")  # several names on one FUNKTION line


def test_several_funktion_lines_and_var_forms(gram: CalibrationData) -> None:
    idle = gram["Idle_Speed"]
    assert idle.functions == ("AirPath", "Monitor")  # FUNKTION given on two lines
    assert idle.variant == "Engine=D20 Market=EU"  # quoted value, comma separator
    us = gram["Idle_Speed_US"]
    assert (us.variant, us.value, us.display_name) == (
        "Engine=D16 Market=US",
        150.0,
        "Idle.Speed.US",
    )


def test_text_rows_and_text_axes(gram: CalibrationData) -> None:
    assert gram["Mode_Names"].value.tolist() == ["Off", "Warmup", "Run"]
    np.testing.assert_array_equal(gram["Trim_2D"].value, [[-0.125, 2.0], [3.0, 0.5]])
    ratio = gram.curve("Gear_Ratio_CL")
    assert ratio.x.is_text and ratio.x.values.tolist() == ["First", "Second", "Third"]
    assert ratio.value.tolist() == [3.8, 2.1, 1.4]
    mode = gram.curve("Mode_By_Speed")  # TEXT row continued on a line of quoted texts
    assert mode.value.tolist() == ["Idle", "Part", "Full"]
    lim = gram.map("Limit_KF")
    assert lim.x.values.tolist() == ["Eco", "Sport"]
    assert lim.y.values.tolist() == ["Summer", "Winter"]
    assert lim.value.tolist() == [[300, 350], [280, 330]]


def test_decreasing_axes_kept_as_they_are(gram: CalibrationData) -> None:
    c = gram.curve("Coolant_Corr_Dec")
    assert c.x.monotony == "decreasing"
    assert c.x.values.tolist() == [90.0, 40.0, 0.0, -20.0]
    assert c.value.tolist() == [1.0, 1.02, 1.15, 1.3]
    m = gram.map("Dec_KF")
    assert m.y.values.tolist() == [80.0, -10.0] and m.value[1].tolist() == [4, 5, 6]


def test_every_construct_round_trips(gram: CalibrationData) -> None:
    text = dcm.dumps(gram)
    back = dcm.loads(text)
    assert back.equals(gram), back.differences(gram)
    assert dcm.dumps(back) == text
    for kw in ("MODULKOPF Autor", "VARIANTENKODIERUNG", "KRITERIUM Market EU US CN", "TEXTSTRING"):
        assert kw in text
    assert 'ST_TX/X "First" "Second" "Third"' in text
    assert 'ST_TX/Y "Winter"' in text and 'TEXT "Off" "Warmup" "Run"' in text
    assert "ST/X 90.0 40.0 0.0 -20.0" in text


def test_quoted_variant_with_blank_round_trips() -> None:
    text = 'FESTWERT A\n  VAR Body="Estate car", Engine=D20\n  WERT 1\nEND\n'
    cal = dcm.loads(text)
    assert cal["A"].variant == 'Body="Estate car" Engine=D20'
    assert dcm.loads(dcm.dumps(cal)).equals(cal)


def test_crlf_tabs_and_bom(tmp_path: Path) -> None:
    ref = load_file(GRAMMAR)
    text = GRAMMAR.read_text().replace("   ", "\t")
    p = tmp_path / "crlf.dcm"
    p.write_bytes(b"\xef\xbb\xbf" + text.replace("\n", "\r\n").encode("utf-8"))
    assert load_file(p).equals(ref)


@pytest.mark.parametrize("encoding", ["latin-1", "gbk", "gb2312", "utf-8"])
def test_encodings_detected_and_forced(tmp_path: Path, encoding: str) -> None:
    name = "AGR-Ventil Stellung äöü" if encoding in ("latin-1", "utf-8") else "废气再循环阀位置"
    text = f'FESTWERT EGR\n  LANGNAME "{name}"\n  WERT 1\nEND\n'
    p = tmp_path / "enc.dcm"
    p.write_bytes(text.encode(encoding))
    assert load_file(p)["EGR"].long_name == name
    assert load_file(p, encoding=encoding)["EGR"].long_name == name


def test_wrong_forced_encoding_is_an_error(tmp_path: Path) -> None:
    p = tmp_path / "latin.dcm"
    p.write_bytes('FESTWERT A\n  LANGNAME "ä"\n  WERT 1\nEND\n'.encode("latin-1"))
    with pytest.raises(FormatError, match=r"line 2: not valid utf-8"):
        load_file(p, encoding="utf-8")
    with pytest.raises(ConfigError, match="unknown text encoding"):
        load_file(p, encoding="no-such-codec")


@pytest.mark.parametrize("text", ["", "\n\n  \t\n", "* only\n! comments\n. here\n"])
def test_empty_file_is_an_error(tmp_path: Path, text: str) -> None:
    p = tmp_path / "empty.dcm"
    p.write_text(text)
    with pytest.raises(FormatError, match="empty file"):
        load_file(p)


BROKEN = """KONSERVIERUNG_FORMAT 2.0
FESTWERT Good_1
  WERT 1
END
KENNLINIE Bad_Count 3
  ST/X 1 2 3
  WERT 1 2
END
FESTWERTEBLOCK Bad_Mixed 2
  WERT 1
  TEXT "a"
END
KENNFELD_3D Cube 2 2 2
  WERT 1 2 3 4 5 6 7 8
END
FESTWERT Good_1
  WERT 2
END
KENNLINIE Good_2 2
  ST/X 2 1
  WERT 5 6
END
"""


def test_unsupported_labels_refuse_the_file_with_the_whole_list() -> None:
    with pytest.raises(UnsupportedContentError) as info:
        dcm.loads(BROKEN, source="b.dcm")
    got = [(s.name, s.line) for s in info.value.skipped]
    assert got == [("Bad_Count", 7), ("Bad_Mixed", 11), ("Cube", 13), ("Good_1", 16)]
    msg = str(info.value)
    assert msg.startswith("b.dcm, line 7: 4 labels cannot be read")
    assert "mixes WERT and TEXT" in msg and "unknown keyword 'KENNFELD_3D'" in msg
    assert "duplicate label 'Good_1'" in msg and "--skip-unsupported" in msg


def test_skip_unsupported_reads_the_rest_and_lists_what_it_skipped(
    caplog: pytest.LogCaptureFixture,
) -> None:
    cal = dcm.loads(BROKEN, source="b.dcm", skip_unsupported=True)
    assert cal.names() == ["Good_1", "Good_2"]
    assert cal.value("Good_1") == 1.0 and cal["Good_2"].x.values.tolist() == [2.0, 1.0]
    assert [s.name for s in cal.skipped] == ["Bad_Count", "Bad_Mixed", "Cube", "Good_1"]
    assert "nx = 3, found 2 WERT" in cal.skipped[0].reason
    assert sum("skipped label" in r.getMessage() for r in caplog.records) == 4


def test_structural_faults_are_never_skipped() -> None:
    with pytest.raises(FormatError, match="missing END"):
        dcm.loads("FESTWERT A\n  WERT 1\nFESTWERT B\n  WERT 2\nEND\n", skip_unsupported=True)


def test_ecu_refuses_a_decreasing_axis_and_says_so() -> None:
    cal = to_caldata(baseline_calibration())
    soi = cal.map("SOI_Main_KF")
    flipped = CalibrationData()
    for lab in cal:
        if lab.name == "SOI_Main_KF":
            lab = CalibrationData.map_label(
                lab.name,
                Axis(soi.x.values[::-1], soi.x.unit),
                soi.y,
                soi.value[:, ::-1],
                unit=soi.unit,
            )
        flipped.add(lab)
    with pytest.raises(
        ConfigError, match=r"x axis is a decreasing axis .*needs strictly increasing"
    ):
        from_caldata(flipped)


def test_json_carries_every_dcm_construct_and_csv_refuses_what_it_cannot(
    gram: CalibrationData,
) -> None:
    from plant.ecu.formats import dumps, loads

    back = loads(dumps(gram, "json"), "json")
    assert back.equals(gram), back.differences(gram)
    with pytest.raises(FormatError, match="CSV cannot carry the DCM module header"):
        dumps(gram, "csv")
    only_text = CalibrationData([gram["Mode_Names"]])
    with pytest.raises(FormatError, match="text values or text axis of label 'Mode_Names'"):
        dumps(only_text, "csv")


def test_cli_export_skip_unsupported(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from calibrate.cli import main

    src = tmp_path / "broken.dcm"
    src.write_text(BROKEN)
    out = tmp_path / "out.json"
    assert main(["export", str(src), "-o", str(out)]) == 2
    assert "4 labels cannot be read" in capsys.readouterr().err and not out.exists()
    assert main(["export", str(src), "-o", str(out), "--skip-unsupported", "--json"]) == 0
    import json

    payload = json.loads(capsys.readouterr().out)
    assert payload["labels"] == 2
    assert [s["label"] for s in payload["skipped"]] == ["Bad_Count", "Bad_Mixed", "Cube", "Good_1"]
    assert payload["skipped"][2] == {
        "label": "Cube",
        "line": 13,
        "element": None,
        "reason": "unknown keyword 'KENNFELD_3D'",
    }
