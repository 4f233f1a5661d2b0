"""CSV (long format) and JSON (versioned schema): hand-written input and errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from plant.ecu.caldata import CalibrationData
from plant.ecu.formats import csvfmt, jsonfmt
from plant.errors import FormatError

HEADER = "label,kind,role,i,j,value,unit,axis\n"

CSV_MAP = (
    HEADER
    + """\
SOI_Main_KF,map,long_name,,,Main injection timing,,
SOI_Main_KF,map,value,1,1,2.5,degCA,
SOI_Main_KF,map,value,0,0,2.0,degCA,
SOI_Main_KF,map,value,0,1,3.5,degCA,
SOI_Main_KF,map,value,1,0,1.0,degCA,
SOI_Main_KF,map,x,1,,2000.0,rpm,
SOI_Main_KF,map,x,0,,1000.0,rpm,
SOI_Main_KF,map,y,0,,50.0,Nm,N_Ax
SOI_Main_KF,map,y,1,,150.0,Nm,N_Ax
"""
)


def test_csv_hand_written_rows_in_any_order() -> None:
    cal = csvfmt.loads(CSV_MAP)
    m = cal.map("SOI_Main_KF")
    assert m.value.tolist() == [[2.0, 3.5], [1.0, 2.5]]
    assert m.x.values.tolist() == [1000.0, 2000.0] and m.x.name is None
    assert (m.y.name, m.y.unit, m.unit, m.long_name) == (
        "N_Ax",
        "Nm",
        "degCA",
        "Main injection timing",
    )


def test_csv_documented_example_reads() -> None:
    doc = csvfmt.__doc__ or ""
    example = doc[doc.rindex("    label,kind,role") :].splitlines()
    text = "\n".join(line[4:] for line in example if line.startswith("    ")) + "\n"
    m = csvfmt.loads(text).map("SOI_Main_KF")
    assert m.value.tolist() == [[2.0, 3.5], [1.0, 2.5]]


@pytest.mark.parametrize(
    ("text", "line", "match"),
    [
        ("label,kind\n", 1, r"header must be"),
        ("", 1, r"header row is missing"),
        (HEADER + "A,value,value,,,abc,,\n", 2, r"bad number 'abc'"),
        (HEADER + "A,scalar,value,,,1,,\n", 2, r"unknown kind 'scalar'"),
        (HEADER + "A,value,valu,,,1,,\n", 2, r"unknown role 'valu'"),
        (
            HEADER + "A,value,value,,,1,,\nB,value,value,,,1,,\nA,value,value,,,2,,\n",
            4,
            r"rows of label 'A' are not contiguous",
        ),
        (
            HEADER + "A,value_block,value,0,,1,,\nA,value_block,value,2,,1,,\n",
            2,
            r"missing value index\(es\) \[1\]",
        ),
        (
            HEADER + "A,value_block,value,0,,1,,\nA,value_block,value,0,,1,,\n",
            3,
            r"value\[0\] given twice",
        ),
        (
            HEADER + "A,value_block,value,0,,1,u,\nA,value_block,value,1,,1,v,\n",
            3,
            r"unit 'v' differs",
        ),
        (
            HEADER + "A,value_block,value,0,0,1,,\nA,value_block,value,1,,1,,\n",
            3,
            r"mix 2 and 1 indices",
        ),
        (HEADER + "A,value_block,value,-1,,1,,\n", 2, r"bad index i = '-1'"),
        (HEADER + "A,curve,value,0,,1,,\nA,curve,y,0,,1,,\n", 3, r"a curve has no y axis"),
        (HEADER + "A,map,value,0,0,1,,\nA,map,x,0,,1,,\n", 2, r"a map needs a y axis"),
        (
            CSV_MAP.replace("SOI_Main_KF,map,x,1,,2000.0", "SOI_Main_KF,map,x,1,,1000.0"),
            2,
            r"not strictly increasing",
        ),
        (
            CSV_MAP.replace("SOI_Main_KF,map,value,1,0,1.0,degCA,\n", ""),
            2,
            r"grid 2 x 2 is incomplete; missing \[\(1, 0\)\]",
        ),
        (HEADER + "A,boolean,value,,,yes,,\n", 2, r"'true' or 'false'"),
        (
            HEADER + "A,value,value,,,1,,\nf,function,version,,,1,,\n",
            3,
            r"function rows must come before the labels",
        ),
        (HEADER + "A,value,value,,,1\n", 2, r"expected 8 columns, got 6"),
    ],
)
def test_csv_errors_name_the_line(text: str, line: int, match: str) -> None:
    with pytest.raises(FormatError, match=match) as info:
        csvfmt.loads(text, source="bad.csv")
    assert info.value.line == line


def test_json_schema_and_defaults() -> None:
    doc = {
        "format": "hil-calibrate/caldata",
        "version": 1,
        "labels": [
            {"name": "A", "kind": "value", "value": 3},
            {"name": "C", "kind": "curve", "value": [1, 2], "x": {"values": [0, 1]}},
        ],
    }
    cal = jsonfmt.loads(json.dumps(doc))
    assert cal["A"].value == 3.0 and isinstance(cal["A"].value, float)
    assert cal["C"].x.unit == "" and cal["C"].x.name is None
    assert cal.provenance == {} and cal.functions == {}


def test_json_floats_exact() -> None:
    vals = np.array([0.1, 1 / 3, 5e-324, 1.7976931348623157e308, -0.0])
    cal = CalibrationData([CalibrationData.block_label("B", vals)])
    assert jsonfmt.loads(jsonfmt.dumps(cal))["B"].value.tobytes() == vals.tobytes()


def _doc(**label: object) -> str:
    base = {"name": "A", "kind": "value", "value": 1.0}
    base.update(label)
    return json.dumps({"format": "hil-calibrate/caldata", "version": 1, "labels": [base]})


@pytest.mark.parametrize(
    ("text", "element", "match"),
    [
        ('{"format": "other"}', "$.format", r"not calibration data"),
        (
            '{"format": "hil-calibrate/caldata", "version": 2}',
            "$.version",
            r"unsupported schema version 2",
        ),
        (
            '{"format": "hil-calibrate/caldata", "version": 1, "extra": 1}',
            "$",
            r"unknown key\(s\) \['extra'\]",
        ),
        (_doc(value=True), "$.labels[0](A)", r"must be a number"),
        (
            _doc(kind="map", value=[[1, 2]], x={"values": [1, 2]}),
            "$.labels[0](A)",
            r"needs a y axis",
        ),
        (
            _doc(kind="curve", value=[1, 2], x={"values": [2, 2]}),
            "$.labels[0](A).x",
            r"not strictly increasing",
        ),
        (
            _doc(kind="curve", value=[1, None], x={"values": [1, 2]}),
            "$.labels[0](A).value[1]",
            r"expected a number, got None",
        ),
        (_doc(colour="red"), "$.labels[0]", r"unknown key\(s\) \['colour'\]"),
        (_doc(fixed="yes"), "$.labels[0](A).fixed", r"fixed must be true or false"),
        (
            '{"format": "hil-calibrate/caldata", "version": 1, "labels": [{"name": "A", '
            '"kind": "value", "value": NaN}]}',
            None,
            r"NaN is not allowed",
        ),
    ],
)
def test_json_errors_name_the_path(text: str, element: str | None, match: str) -> None:
    with pytest.raises(FormatError, match=match) as info:
        jsonfmt.loads(text, source="bad.json")
    assert info.value.element == element


def test_json_syntax_error_has_line() -> None:
    with pytest.raises(FormatError, match="invalid JSON") as info:
        jsonfmt.loads('{\n "format": "hil-calibrate/caldata",\n "version": 1,\n', "t.json")
    assert info.value.line == 4
