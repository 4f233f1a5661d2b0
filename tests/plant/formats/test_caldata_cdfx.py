"""CDFX (CDF 2.0) reader and writer: the reference skeleton, COM_AXIS, errors with paths."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from plant.ecu.caldata import Axis, CalibrationData, Label
from plant.ecu.formats import cdfx, load_file
from plant.errors import FormatError

DATA = Path(__file__).parent / "data"
TREE = "/MSRSW/SW-SYSTEMS/SW-SYSTEM/SW-INSTANCE-SPEC/SW-INSTANCE-TREE"


@pytest.fixture(scope="module")
def hand() -> CalibrationData:
    return load_file(DATA / "handwritten.cdfx")


def test_reads_reference_skeleton(hand: CalibrationData) -> None:
    assert hand.names() == [
        "SOI_Main_KF",
        "Rail_CL",
        "Speed_Axis",
        "EGR_Enable",
        "Cal_Label",
        "Idle_Speed",
        "Trim",
    ]
    soi = hand.map("SOI_Main_KF")
    assert soi.value.tolist() == [[2.0, 3.5, 5.0, 6.0], [1.0, 2.5, 4.0, 5.5], [0.0, 1.5, 3.0, 4.5]]
    assert soi.x.values.tolist() == [1000, 2000, 3000, 4000]
    assert soi.y.values.tolist() == [50, 150, 250]
    assert (soi.unit, soi.x.unit, soi.y.unit, soi.long_name, soi.function) == (
        "degCA",
        "rpm",
        "Nm",
        "Main injection timing",
        "InjTiming",
    )


def test_com_axis_reference_resolved_from_later_instance(hand: CalibrationData) -> None:
    rail = hand.curve("Rail_CL")
    assert rail.x.name == "Speed_Axis"
    assert rail.x.values.tolist() == [800, 2000, 4000]
    assert rail.x.unit == "rpm"  # taken from the COM_AXIS instance
    assert hand["Speed_Axis"].kind == "axis"


def test_scalar_kinds(hand: CalibrationData) -> None:
    assert hand["EGR_Enable"].value is True
    assert hand["Cal_Label"].value == "REV_C & <final>"
    assert hand["Idle_Speed"].value == 780.0
    assert hand["Trim"].value.tolist() == [[1, 2, 3], [4, 5, 6]]


def test_round_trip_of_handwritten(hand: CalibrationData) -> None:
    text = cdfx.dumps(hand)
    assert cdfx.loads(text).equals(hand)
    assert cdfx.dumps(cdfx.loads(text)) == text


def test_writer_never_reads_the_clock() -> None:
    """Without a provenance date there is no change history, so the text is the same whenever
    it is written (the exporter stamps the export time into the provenance)."""
    cal = CalibrationData(provenance={"campaign": "demo"})
    cal.add(Label("K", "value", 1.0))
    text = cdfx.dumps(cal)
    assert "SW-CS-HISTORY" not in text
    assert cdfx.dumps(cdfx.loads(text)) == text


def test_writer_structure_com_axis_and_history() -> None:
    cal = CalibrationData(
        provenance={"campaign": "demo", "model_hash": "ab" * 32, "date": "2026-12-19T10:00:00Z"},
        functions={"AirPath": ("1.0", "Air path")},
    )
    cal.add(CalibrationData.axis_label("N_Ax", [1000.0, 2000.0], "rpm"))
    cal.add(
        CalibrationData.map_label(
            "M",
            Axis([1000.0, 2000.0], "rpm", "N_Ax"),
            [1.0, 2.0],
            [[1, 2], [3, 4]],
            function="AirPath",
            y_unit="Nm",
        )
    )
    root = ET.fromstring(cdfx.dumps(cal))
    assert root.findtext("CATEGORY") == "CDF20"
    tree = root.find("SW-SYSTEMS/SW-SYSTEM/SW-INSTANCE-SPEC/SW-INSTANCE-TREE")
    assert tree.find("SW-CS-HISTORY") is None  # not allowed there by the CDF 2.0 schema
    sdg = root.find("SDGS/SDG[@GID='hil-calibrate:provenance']")
    sds = {sd.get("GID"): sd.text for sd in sdg.iterfind("SD")}
    assert sds == {"campaign": "demo", "model_hash": "ab" * 32, "date": "2026-12-19T10:00:00Z"}
    desc = root.find("SDGS/SDG[@GID='hil-calibrate:function-descriptions']/SD")
    assert (desc.get("GID"), desc.text) == ("AirPath", "Air path")
    coll = tree.find("SW-CS-COLLECTIONS/SW-CS-COLLECTION")
    assert (
        coll.findtext("CATEGORY"),
        coll.findtext("SW-FEATURE-REF"),
        coll.findtext("REVISION"),
    ) == ("FEATURE", "AirPath", "1.0")
    entry = tree.find(
        "SW-INSTANCE/SW-INSTANCE-PROPS-VARIANTS/SW-INSTANCE-PROPS-VARIANT/SW-CS-HISTORY/CS-ENTRY"
    )
    assert [c.tag for c in entry] == ["STATE", "DATE", "CSUS", "CSTO"]
    assert entry.findtext("CSUS") == "hil-calibrate"
    assert entry.findtext("DATE") == "2026-12-19T10:00:00Z"
    insts = tree.findall("SW-INSTANCE")
    assert [i.findtext("CATEGORY") for i in insts] == ["COM_AXIS", "MAP"]
    conts = insts[1].findall(
        "SW-INSTANCE-PROPS-VARIANTS/SW-INSTANCE-PROPS-VARIANT/SW-AXIS-CONTS/SW-AXIS-CONT"
    )
    assert [c.findtext("CATEGORY") for c in conts] == ["COM_AXIS", "STD_AXIS"]
    assert conts[0].findtext("SW-INSTANCE-REF") == "N_Ax"
    vgs = insts[1].findall(".//SW-VALUE-CONT/SW-VALUES-PHYS/VG")
    assert [vg.findtext("LABEL") for vg in vgs] == ["1.0", "2.0"]
    assert [[v.text for v in vg.findall("V")] for vg in vgs] == [["1.0", "2.0"], ["3.0", "4.0"]]
    assert insts[1].findtext("SW-FEATURE-REF") == "AirPath"


def test_namespaced_file_is_read() -> None:
    text = (
        (DATA / "handwritten.cdfx")
        .read_text()
        .replace("<MSRSW>", '<MSRSW xmlns="http://www.asam.net/schema/cdf">')
    )
    assert len(cdfx.loads(text)) == 7


def test_text_with_markup_and_cr_round_trips() -> None:
    t = "a < b & c > d \"q\" 'x'\r\n  tab\t end  "
    cal = CalibrationData([CalibrationData.text_label("T", t, long_name="<&>")])
    assert cdfx.loads(cdfx.dumps(cal))["T"].value == t


def test_control_character_cannot_be_written() -> None:
    cal = CalibrationData([CalibrationData.text_label("T", "bell\x07")])
    with pytest.raises(FormatError, match=r"cannot carry the character '\\x07'.*'T'"):
        cdfx.dumps(cal)


def test_truncated_file_names_open_element() -> None:
    text = (DATA / "handwritten.cdfx").read_text()
    cut = text[: text.index("<V>4000.0</V>") + 5]
    with pytest.raises(FormatError, match="not well-formed") as info:
        cdfx.loads(cut, source="cut.cdfx")
    assert info.value.element is not None
    assert "SW-INSTANCE[1]/SW-INSTANCE-PROPS-VARIANTS[1]" in info.value.element
    assert info.value.element.endswith("/SW-VALUES-PHYS[1]/V[4]")
    assert info.value.line is not None and "cut.cdfx" in str(info.value)


def _mutate(old: str, new: str) -> str:
    text = (DATA / "handwritten.cdfx").read_text()
    assert old in text
    return text.replace(old, new, 1)


@pytest.mark.parametrize(
    ("text", "element", "match"),
    [
        (
            _mutate("<V>3.5</V>", "<V>3,5</V>"),
            f"{TREE}/SW-INSTANCE[1]/SW-INSTANCE-PROPS-VARIANTS/SW-INSTANCE-PROPS-VARIANT/"
            "SW-VALUE-CONT/SW-VALUES-PHYS/VG[1]/V[2]",
            r"bad number '3,5'",
        ),
        (
            _mutate("<CATEGORY>MAP</CATEGORY>", "<CATEGORY>MAP_ARRAY</CATEGORY>"),
            f"{TREE}/SW-INSTANCE[1]/CATEGORY",
            r"unsupported category 'MAP_ARRAY'",
        ),
        (
            _mutate("<V>6.0</V></VG>", "</VG>"),
            f"{TREE}/SW-INSTANCE[1]/SW-INSTANCE-PROPS-VARIANTS/SW-INSTANCE-PROPS-VARIANT/"
            "SW-VALUE-CONT/SW-VALUES-PHYS/VG[1]",
            r"4 x breakpoints but 3 V",
        ),
        (
            _mutate("<LABEL>150.0</LABEL>", "<LABEL>151.0</LABEL>"),
            f"{TREE}/SW-INSTANCE[1]/SW-INSTANCE-PROPS-VARIANTS/SW-INSTANCE-PROPS-VARIANT/"
            "SW-VALUE-CONT/SW-VALUES-PHYS/VG[2]/LABEL",
            r"does not match the y breakpoint",
        ),
        (
            _mutate("<V>2000.0</V><V>3000.0</V>", "<V>3000.0</V><V>2000.0</V>"),
            f"{TREE}/SW-INSTANCE[1]/SW-INSTANCE-PROPS-VARIANTS/SW-INSTANCE-PROPS-VARIANT/"
            "SW-AXIS-CONTS/SW-AXIS-CONT[1]",
            r"not strictly increasing",
        ),
        (
            _mutate("<SHORT-NAME>Speed_Axis</SHORT-NAME>", "<SHORT-NAME>Other_Axis</SHORT-NAME>"),
            f"{TREE}/SW-INSTANCE[2]/SW-INSTANCE-PROPS-VARIANTS/SW-INSTANCE-PROPS-VARIANT/"
            "SW-AXIS-CONTS/SW-AXIS-CONT",
            r"no COM_AXIS instance of that name",
        ),
        (
            _mutate("<SW-ARRAYSIZE><V>3</V><V>2</V>", "<SW-ARRAYSIZE><V>2</V><V>3</V>"),
            f"{TREE}/SW-INSTANCE[7]/SW-INSTANCE-PROPS-VARIANTS/SW-INSTANCE-PROPS-VARIANT/"
            "SW-VALUE-CONT/SW-ARRAYSIZE",
            r"SW-ARRAYSIZE \[2, 3\] does not match",
        ),
        (
            _mutate("<SW-SYSTEMS>", "<SW-SYSTEMZ>").replace(
                "</SW-SYSTEM></SW-SYSTEMS>", "</SW-SYSTEM></SW-SYSTEMZ>"
            ),
            "/MSRSW",
            r"missing element SW-SYSTEMS",
        ),
        (
            _mutate("<VT>true</VT>", "<VT>maybe</VT>"),
            f"{TREE}/SW-INSTANCE[4]/SW-INSTANCE-PROPS-VARIANTS/SW-INSTANCE-PROPS-VARIANT/"
            "SW-VALUE-CONT/SW-VALUES-PHYS",
            r"BOOLEAN needs one V of 0/1 or true/false",
        ),
        ("<?xml version='1.0'?><CDF/>", "/CDF", r"not MSRSW"),
    ],
)
def test_malformed_cdfx_reports_element_path(text: str, element: str, match: str) -> None:
    with pytest.raises(FormatError, match=match) as info:
        cdfx.loads(text, source="bad.cdfx")
    assert info.value.element == element
    assert str(info.value).startswith(f"bad.cdfx, {element}: ")


def test_fixed_axes_written_as_fix_axis() -> None:
    cal = CalibrationData([CalibrationData.curve_label("C", [1, 2, 3], [4, 5, 6], fixed=True)])
    text = cdfx.dumps(cal)
    assert "<CATEGORY>FIX_AXIS</CATEGORY>" in text
    assert cdfx.loads(text)["C"].fixed is True


def test_variant_criteria_round_trip_and_vcd_tree() -> None:
    cal = CalibrationData([CalibrationData.value_label("V", 2.5, variant="Eng=D20 Mkt=EU")])
    text = cdfx.dumps(cal)
    assert "<CATEGORY>VCD</CATEGORY>" in text
    assert cdfx.loads(text)["V"].variant == "Eng=D20 Mkt=EU"
    bad = _mutate(
        "<SW-VALUE-CONT><UNIT-DISPLAY-NAME>rpm</UNIT-DISPLAY-NAME>",
        "<SW-VCD-CRITERION-VALUES><SW-VCD-CRITERION-VALUE><SW-VCD-CRITERION-REF>E"
        "</SW-VCD-CRITERION-REF><VT>two words</VT></SW-VCD-CRITERION-VALUE>"
        "</SW-VCD-CRITERION-VALUES><SW-VALUE-CONT>",
    )
    got = cdfx.loads(bad)["Idle_Speed"]  # a value with a blank: quoted, as DCM writes it
    assert got.variant == 'E="two words"'
    assert cdfx.loads(cdfx.dumps(CalibrationData([got])))["Idle_Speed"].variant == got.variant


def test_values_bit_exact() -> None:
    vals = np.array([0.1, 1 / 3, 1e-300, 5e-324, -0.0, 1.7976931348623157e308])
    cal = CalibrationData([CalibrationData.block_label("B", vals)])
    assert cdfx.loads(cdfx.dumps(cal))["B"].value.tobytes() == vals.tobytes()
