"""DCM reader and writer: hand-written files, every keyword, errors with the line number."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from plant.ecu.caldata import Axis, CalibrationData
from plant.ecu.formats import dcm, load_file
from plant.errors import FormatError

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def hand() -> CalibrationData:
    return load_file(DATA / "handwritten.dcm")


def test_handwritten_reads_every_block(hand: CalibrationData) -> None:
    assert hand.names() == [
        "EGR_Enable",
        "SW_Version",
        "Idle_Speed",
        "Cyl_Trim",
        "Trim_Matrix",
        "Speed_Axis",
        "Boost_CL",
        "Coolant_Corr",
        "Rail_CL",
        "SOI_Main_KF",
        "Smoke_Limit",
        "EGR_KF",
    ]
    assert hand.functions == {
        "AirPath": ("1.0", "Air path set-points"),
        "InjTiming": ("2.1.3", "Injection timing"),
    }
    assert hand.kinds() == {
        "value": 2,
        "text": 1,
        "value_block": 2,
        "axis": 1,
        "curve": 3,
        "map": 3,
    }


def test_handwritten_scalars_and_texts(hand: CalibrationData) -> None:
    egr = hand["EGR_Enable"]
    assert (egr.kind, egr.value, egr.unit, egr.long_name, egr.function) == (
        "value",
        1.0,
        "-",
        "EGR enable",
        "AirPath",
    )
    assert hand["SW_Version"].value == 'V1.2 "beta"'
    idle = hand["Idle_Speed"]  # tab separated, bare DISPLAYNAME, VAR
    assert (idle.value, idle.unit, idle.display_name, idle.variant) == (
        780.0,
        "rpm",
        "Idle.Speed",
        "Engine=D20",
    )


def test_handwritten_blocks(hand: CalibrationData) -> None:
    np.testing.assert_array_equal(hand["Cyl_Trim"].value, [0.1, -0.2, 0.05, 0.0])
    assert hand["Cyl_Trim"].unit == "mg"
    np.testing.assert_array_equal(hand["Trim_Matrix"].value, [[1, 2, 3], [4, 5, 6]])


def test_handwritten_curves_all_keywords(hand: CalibrationData) -> None:
    b = hand.curve("Boost_CL")
    np.testing.assert_array_equal(b.x.values, [1000, 2000, 3000])
    np.testing.assert_array_equal(b.value, [1.1, 1.6, 2.2])
    assert (b.x.unit, b.unit, b.fixed, b.x.name) == ("rpm", "bar", False, None)
    assert hand["Coolant_Corr"].fixed is True
    r = hand.curve("Rail_CL")  # GRUPPENKENNLINIE, wrapped ST/X and a bare continuation row
    assert r.x.name == "Speed_Axis"
    np.testing.assert_array_equal(r.x.values, hand["Speed_Axis"].value)
    np.testing.assert_array_equal(r.value, [400, 600, 800, 1000, 1200, 1400, 1500, 1600])


def test_handwritten_maps_all_keywords(hand: CalibrationData) -> None:
    soi = hand.map("SOI_Main_KF")
    np.testing.assert_array_equal(soi.x.values, [1000, 2000, 3000, 4000])
    np.testing.assert_array_equal(soi.y.values, [50, 150, 250])
    # rows per y breakpoint: value[j, i] at (x[i], y[j])
    assert soi.value[0, 1] == 3.5 and soi.value[2, 0] == 0.0
    assert (soi.unit, soi.x.unit, soi.y.unit, soi.long_name, soi.function) == (
        "degCA",
        "rpm",
        "Nm",
        "Main injection timing",
        "InjTiming",
    )
    smoke = hand.map("Smoke_Limit")
    assert smoke.fixed and smoke.value.tolist() == [[20, 40], [30, 60]]
    egr = hand.map("EGR_KF")  # GRUPPENKENNFELD with wrapped WERT rows
    assert egr.x.name == "Speed_Axis" and egr.y.name is None
    assert egr.value.shape == (2, 8)
    assert egr.value[0].tolist() == [40, 38, 36, 34, 32, 30, 28, 26]
    assert egr.value[1, 7] == 3


def test_handwritten_round_trip_is_exact(hand: CalibrationData) -> None:
    text = dcm.dumps(hand)
    back = dcm.loads(text)
    assert back.equals(hand), back.differences(hand)
    assert dcm.dumps(back) == text


def test_crlf_and_latin1_accepted(tmp_path: Path) -> None:
    text = (DATA / "handwritten.dcm").read_text().replace('"EGR enable"', '"AGR-Ventil ä"')
    p = tmp_path / "crlf.dcm"
    p.write_bytes(text.replace("\n", "\r\n").encode("latin-1"))
    cal = load_file(p)
    assert cal["EGR_Enable"].long_name == "AGR-Ventil ä"
    assert len(cal) == 12


def test_writer_wraps_six_values_a_line_and_repeats_keyword() -> None:
    cal = CalibrationData([CalibrationData.curve_label("C", np.arange(14.0), np.arange(14.0))])
    lines = dcm.dumps(cal).splitlines()
    stx = [ln for ln in lines if ln.strip().startswith("ST/X")]
    assert [len(ln.split()) - 1 for ln in stx] == [6, 6, 2]


def test_gruppen_without_sstx_finds_axis_by_breakpoints() -> None:
    text = """KONSERVIERUNG_FORMAT 2.0
STUETZSTELLENVERTEILUNG N_Ax 3
  EINHEIT_X "rpm"
  ST/X 1 2 3
END
GRUPPENKENNLINIE C 3
  EINHEIT_X "rpm"
  ST/X 1 2 3
  WERT 4 5 6
END
"""
    cal = dcm.loads(text)
    assert cal["C"].x.name == "N_Ax"


def test_boolean_cannot_be_written_and_says_so() -> None:
    cal = CalibrationData([CalibrationData.boolean_label("Flag_B", True)])
    with pytest.raises(FormatError, match=r"'Flag_B' of kind 'boolean'"):
        dcm.dumps(cal)


def test_text_escaping_round_trip() -> None:
    text = 'a "quoted" back\\slash\nnew line\ttab\r'
    cal = CalibrationData([CalibrationData.text_label("T", text, long_name='say "hi"')])
    back = dcm.loads(dcm.dumps(cal))
    assert back["T"].value == text and back["T"].long_name == 'say "hi"'


def test_provenance_in_header_comments() -> None:
    cal = CalibrationData(
        [CalibrationData.value_label("V", 1.0)],
        provenance={"campaign": "demo", "model_hash": "ab" * 32},
    )
    text = dcm.dumps(cal)
    assert '* @provenance campaign "demo"' in text.splitlines()[:4]
    assert dcm.loads(text).provenance == cal.provenance


def test_full_precision() -> None:
    vals = [0.1, 1 / 3, 1e-300, 123456789.123456789, -0.0, 5e-324]
    cal = CalibrationData([CalibrationData.block_label("B", vals)])
    back = dcm.loads(dcm.dumps(cal))
    assert back["B"].value.tobytes() == np.array(vals).tobytes()


def test_shared_axis_disagreeing_with_axis_label_is_an_error() -> None:
    text = """STUETZSTELLENVERTEILUNG N_Ax 3
  ST/X 1 2 3
END
GRUPPENKENNLINIE C 3
*SSTX N_Ax
  ST/X 1 2 4
  WERT 4 5 6
END
"""
    with pytest.raises(FormatError, match=r"line 4.*shared axis 'N_Ax' differ"):
        dcm.loads(text)


MAP_OK = """KENNFELD M 3 2
  EINHEIT_X "rpm"
  ST/X 1 2 3
  ST/Y 10
  WERT 1 2 3
  ST/Y 20
  WERT 4 5 6
END
"""


@pytest.mark.parametrize(
    ("text", "line", "match"),
    [
        (MAP_OK.replace("WERT 4 5 6", "WERT 4 5"), 6, r"WERT row at ST/Y 20.0 has 2 values"),
        (MAP_OK.replace("KENNFELD M 3 2", "KENNFELD M 3 3"), 8, r"ny = 3, found 2 ST/Y"),
        (MAP_OK.replace("ST/X 1 2 3", "ST/X 1 2"), 3, r"nx = 3, found 2 ST/X"),
        (MAP_OK.replace("ST/X 1 2 3", "ST/X 1 3 2"), 3, r"not strictly increasing"),
        (MAP_OK.replace("ST/Y 20", "ST/Y 10"), 4, r"not strictly increasing"),
        (MAP_OK.replace("WERT 1 2 3", "WERT 1 2,5 3"), 5, r"bad number '2,5'"),
        (MAP_OK.replace("WERT 1 2 3", "WERT 1 nan 3"), 5, r"bad number 'nan'"),
        (MAP_OK.replace("END\n", ""), 1, r"no END"),
        (MAP_OK.replace("EINHEIT_X", "EINHEIT_Q"), 2, r"unknown keyword 'EINHEIT_Q'"),
        ("FESTWERT A\n  WERT 1\nEND\nKENLINIE B 2\n", 4, r"unknown keyword 'KENLINIE'"),
        ("FESTWERT A\n  WERT 1\nFESTWERT B\n", 3, r"missing END"),
        ("FESTWERT A\n  WERT 1 2\nEND\n", 2, r"needs one WERT value, got 2"),
        ("FESTWERT A\n  ST/X 1\nEND\n", 2, r"ST/X is not allowed in a FESTWERT"),
        ("FESTWERTEBLOCK A 3 @ 2\n  WERT 1 2 3\nEND\n", 3, r"3 @ 2 = 6 values, found 3"),
        ("KENNLINIE A x\nEND\n", 1, r"bad nx 'x'"),
        ("KENNLINIE A 2\n  ST/X 1 2\n  WERT 1\nEND\n", 3, r"nx = 2, found 1 WERT"),
        ("FESTWERT A\n  WERT 1\nEND\nFESTWERT A\n  WERT 2\nEND\n", 4, r"duplicate label 'A'"),
        ('FESTWERT A\n  TEXT "open\nEND\n', 2, r"unterminated"),
        ("END\n", 1, r"END without an open block"),
        ('FUNKTIONEN\n  FKT A "1"\n', 1, r"FUNKTIONEN block opened at line 1 has no END"),
        ("FESTWERT 1abc\n  WERT 1\nEND\n", 1, r"invalid label name '1abc'"),
    ],
)
def test_malformed_dcm_reports_line(text: str, line: int, match: str) -> None:
    with pytest.raises(FormatError, match=match) as info:
        dcm.loads(text, source="bad.dcm")
    assert info.value.line == line
    assert str(info.value).startswith(f"bad.dcm, line {line}: ")


def test_grouped_map_writes_sstx_and_keyword() -> None:
    ax = Axis([1.0, 2.0], "rpm", "N_Ax")
    cal = CalibrationData([CalibrationData.map_label("M", ax, [1.0, 2.0], [[1, 2], [3, 4]])])
    text = dcm.dumps(cal)
    assert "GRUPPENKENNFELD M 2 2" in text and "*SSTX N_Ax" in text and "*SSTY" not in text
    fixed = CalibrationData(
        [CalibrationData.map_label("M", [1, 2], [1, 2], [[1, 2], [3, 4]], fixed=True)]
    )
    assert "FESTKENNFELD M 2 2" in dcm.dumps(fixed)
