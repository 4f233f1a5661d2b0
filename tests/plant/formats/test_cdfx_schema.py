"""CDFX against the ASAM CDF 2.0 XSD and DTD, a vendor's demo file, and hostile XML.

The schema is ASAM's and is fetched at test time (see ``cdf_schema.py``); lxml validates.
"""

from __future__ import annotations

import importlib.util
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from lxml import etree

from plant.ecu.caldata import Axis, CalibrationData
from plant.ecu.ecu import baseline_calibration
from plant.ecu.formats import UnsupportedContentError, cdfx, load_file
from plant.ecu.labels import to_caldata
from plant.errors import FormatError

sys.path.insert(0, str(Path(__file__).parent))
import cdf_schema

_spec = importlib.util.spec_from_file_location(
    "formats_test_conftest", Path(__file__).parent / "conftest.py"
)
_mod = importlib.util.module_from_spec(_spec)  # by path: "conftest" is ambiguous in a full run
_spec.loader.exec_module(_mod)
make_every_kind = _mod.make_every_kind

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def schema() -> tuple[etree.XMLSchema, etree.DTD, Path]:
    d = cdf_schema.schema_dir()  # raises (the test fails) and says why if it cannot be had
    xsd = etree.XMLSchema(etree.parse(str(d / "cdf_v2.0.0.sl.xsd")))
    dtd = etree.DTD(str(d / "cdf_v2.0.0.sl.dtd"))
    return xsd, dtd, d


def _errors(schema: tuple, text: str) -> list[str]:
    xsd, dtd, _ = schema
    doc = etree.fromstring(text.encode("utf-8"))
    out = []
    if not xsd.validate(doc):
        out += [f"XSD {e.line}: {e.message}" for e in xsd.error_log]
    if not dtd.validate(doc):
        out += [f"DTD {e.line}: {e.message}" for e in dtd.error_log]
    return out


def _cases() -> dict[str, CalibrationData]:
    every = make_every_kind()
    no_prov = make_every_kind()
    no_prov.provenance.clear()
    no_prov.functions.clear()
    several = CalibrationData(functions={"A": ("1", "first"), "B": ("", "")})
    several.add(CalibrationData.value_label("V", 1.0, function="A B", variant='E="x y" M=EU'))
    cube = CalibrationData(
        [CalibrationData.block_label("Cube_3D", np.arange(24.0).reshape(2, 3, 4) / 7, "mg")]
    )
    return {
        "val_blk_3d": cube,
        "every_kind": every,
        "no_provenance_no_functions": no_prov,
        "grammar_2_0_dcm": load_file(DATA / "grammar_2_0.dcm"),
        "handwritten_dcm": load_file(DATA / "handwritten.dcm"),
        "baseline_ecu": to_caldata(baseline_calibration()),
        "several_functions": several,
        "empty": CalibrationData(),
    }


@pytest.mark.parametrize("case", list(_cases()))
def test_every_written_cdfx_validates_against_xsd_and_dtd(schema: tuple, case: str) -> None:
    cal = _cases()[case]
    text = cdfx.dumps(cal)
    assert _errors(schema, text) == []
    back = cdfx.loads(text)
    assert back.equals(cal), back.differences(cal)


def test_history_entry_has_state_date_and_user(schema: tuple) -> None:
    cal = make_every_kind()
    cal.set_provenance("date", "2026-12-19T18:00:00Z")
    cal.set_provenance("user", "jdoe")
    root = etree.fromstring(cdfx.dumps(cal).encode())
    entries = root.findall(".//SW-INSTANCE-PROPS-VARIANT/SW-CS-HISTORY/CS-ENTRY")
    assert len(entries) == len(cal)
    assert [c.tag for c in entries[0]] == ["STATE", "DATE", "CSUS", "CSTO"]
    assert (entries[0].findtext("DATE"), entries[0].findtext("CSUS")) == (
        "2026-12-19T18:00:00Z",
        "jdoe",
    )
    assert root.find("SW-SYSTEMS//SW-INSTANCE-TREE/SW-CS-HISTORY") is None


def test_vendor_demo_file_reads_with_values_intact(schema: tuple) -> None:
    demo = schema[2] / "CDF20demo.cdfx"  # ISO-8859-1, CDF 2.0 demo of a calibration tool
    with pytest.raises(UnsupportedContentError) as info:
        load_file(demo)
    assert len(info.value.skipped) == 3
    cal = load_file(demo, skip_unsupported=True)
    assert {s.name for s in cal.skipped} == {
        "CDF20.Dependent.Ref_1.FW_wU16",  # category misspelt DEPEDNDENT_VALUE in the file
        "CDF20.map.KF_xCURu16u8_yCURu16u8_wU8",  # 7 x values over a 5-point curve axis
        "CDF20.curve.KL_xRESs8_wS16",  # RES_AXIS reference without breakpoints
    }
    assert "unsupported category 'DEPEDNDENT_VALUE'" in cal.skipped[0].reason
    assert cal.skipped[0].element.endswith("SW-INSTANCE[6]/CATEGORY")
    assert cal.value("CDF20.scalar.FW_wU16") == 0.4150517288735618
    assert cal["CDF20.BOOLEAN.FW_wU8"].value is True
    assert cal["CDF20.ASCII.N42_wU8"].value.startswith("CDF20 Test String")
    arr = cal["CDF20.MATRIX_DIM.N341_wS8"]  # VALUE_ARRAY 3 x 4
    assert arr.kind == "value_block" and arr.value.shape == (4, 3)
    assert arr.value[3, 2] == 1.1963255714590899
    com = cal.curve("CDF20.curve.GKL_xCOM_wU16")
    assert com.x.name == "CDF20.axis.X_AXIS_xU16" and com.x.values.tolist() == [2, 5, 6, 14, 16]
    fix = cal.curve("CDF20.curve.FKL_xFIX_wU8")
    assert fix.fixed and fix.x.values[0] == -49.0 and fix.value[5] == 0.4992
    cax = cal.curve("CDF20.axis.X_CU_AXIS_xU16_wU8")  # CURVE_AXIS instance: a curve
    assert cax.x.unit == "°C" and cax.value.tolist() == [0.0, 0.1, 0.2, 0.3, 0.8]
    res = cal["CDF20.axis.X_RE_AXIS_xS8"]  # RES_AXIS instance: its (x, index) pairs
    assert res.value.shape == (7, 2) and res.value[6].tolist() == [85.0, 8.0]
    assert cal.functions["CDF20_Array"] == ("1.10", "")  # REVISION


def test_curve_axis_and_res_axis_references_with_breakpoints() -> None:
    text = cdfx.dumps(
        CalibrationData(
            [CalibrationData.curve_label("C", Axis([3.0, 2.0, 1.0], "K"), [1.0, 2.0, 3.0])]
        )
    )
    for cat in ("CURVE_AXIS", "RES_AXIS"):
        mod = text.replace(
            "<CATEGORY>STD_AXIS</CATEGORY>",
            f"<CATEGORY>{cat}</CATEGORY><SW-INSTANCE-REF>Elsewhere</SW-INSTANCE-REF>",
        )
        c = cdfx.loads(mod).curve("C")
        assert c.x.values.tolist() == [3.0, 2.0, 1.0] and c.x.monotony == "decreasing"


BILLION_LAUGHS = """<?xml version="1.0"?>
<!DOCTYPE MSRSW [
 <!ENTITY a "aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa">
 <!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;">
 <!ENTITY c "&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;">
 <!ENTITY d "&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;">
 <!ENTITY e "&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;">
 <!ENTITY f "&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;">
 <!ENTITY g "&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;">
]>
<MSRSW><SHORT-NAME>&g;</SHORT-NAME><CATEGORY>CDF20</CATEGORY></MSRSW>
"""


def _xxe(secret: Path) -> str:
    return (
        '<?xml version="1.0"?>\n'
        f'<!DOCTYPE MSRSW [ <!ENTITY leak SYSTEM "file://{secret}"> ]>\n'
        "<MSRSW><SHORT-NAME>&leak;</SHORT-NAME><CATEGORY>CDF20</CATEGORY><SW-SYSTEMS>"
        "<SW-SYSTEM><SHORT-NAME>s</SHORT-NAME><SW-INSTANCE-SPEC><SW-INSTANCE-TREE>"
        "<SHORT-NAME>&leak;</SHORT-NAME></SW-INSTANCE-TREE></SW-INSTANCE-SPEC></SW-SYSTEM>"
        "</SW-SYSTEMS></MSRSW>\n"
    )


def test_billion_laughs_is_refused_fast() -> None:
    t0 = time.perf_counter()
    with pytest.raises(FormatError, match="declares entities") as info:
        cdfx.loads(BILLION_LAUGHS, source="laughs.cdfx")
    assert time.perf_counter() - t0 < 1.0
    assert info.value.line == 3


def test_external_entity_is_refused_and_leaks_nothing(tmp_path: Path) -> None:
    secret = tmp_path / "secret.txt"
    secret.write_text("TOP-SECRET-TOKEN")
    with pytest.raises(FormatError, match="declares entities") as info:
        cdfx.loads(_xxe(secret).encode())
    assert "TOP-SECRET-TOKEN" not in str(info.value)


def test_malformed_xml_names_line_column_and_open_element() -> None:
    text = cdfx.dumps(make_every_kind())
    bad = text.replace("<SHORT-NAME>Boost_CL</SHORT-NAME>", "<SHORT-NAME>Boost_CL</SHORT-NAM>")
    with pytest.raises(FormatError) as info:
        cdfx.loads(bad, source="bad.cdfx")
    line = bad[: bad.index("</SHORT-NAM>")].count("\n") + 1
    assert info.value.line == line
    msg = str(info.value)
    assert "SHORT-NAM" in msg and "column" in msg
    assert "SW-INSTANCE[" in info.value.element and info.value.element.endswith("SHORT-NAME[1]")


@pytest.mark.parametrize("kind", ["laughs", "xxe", "malformed", "truncated"])
def test_cli_exits_2_within_a_second_on_hostile_or_malformed_xml(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], kind: str
) -> None:
    from calibrate.cli import main

    secret = tmp_path / "secret.txt"
    secret.write_text("TOP-SECRET-TOKEN")
    text = {
        "laughs": BILLION_LAUGHS,
        "xxe": _xxe(secret),
        "malformed": "<MSRSW><SHORT-NAME>x</MSRSW>",
        "truncated": cdfx.dumps(make_every_kind())[:2000],
    }[kind]
    src = tmp_path / "in.cdfx"
    src.write_text(text)
    assert main(["export", str(src), "-o", str(tmp_path / "warm.json")]) == 2  # imports done
    capsys.readouterr()
    t0 = time.perf_counter()
    rc = main(["export", str(src), "-o", str(tmp_path / "out.json")])
    assert rc == 2 and time.perf_counter() - t0 < 1.0
    err = capsys.readouterr().err
    assert "line" in err and "internal error" not in err and "TOP-SECRET" not in err
    assert not (tmp_path / "out.json").exists()


def test_text_values_and_axes_as_vt() -> None:
    cal = load_file(DATA / "grammar_2_0.dcm")
    root = etree.fromstring(cdfx.dumps(cal).encode())
    inst = {i.findtext("SHORT-NAME"): i for i in root.iter("SW-INSTANCE")}
    vts = [v.text for v in inst["Gear_Ratio_CL"].iterfind(".//SW-AXIS-CONT/SW-VALUES-PHYS/VT")]
    assert vts == ["First", "Second", "Third"]
    lim = inst["Limit_KF"].findall(".//SW-VALUE-CONT/SW-VALUES-PHYS/VG/LABEL")
    assert [e.text for e in lim] == ["Summer", "Winter"]
    assert np.asarray(cdfx.loads(cdfx.dumps(cal))["Mode_Names"].value).tolist() == [
        "Off",
        "Warmup",
        "Run",
    ]


def test_val_blk_of_any_dimension_reads_and_others_refuse_what_they_cannot() -> None:
    from plant.ecu.formats import dumps

    arr = np.arange(120.0).reshape(2, 3, 4, 5) - 0.5
    cal = CalibrationData([CalibrationData.block_label("B4", arr, "-")])
    back = cdfx.loads(cdfx.dumps(cal))["B4"]
    assert back.value.shape == (2, 3, 4, 5) and np.array_equal(back.value, arr)
    with pytest.raises(FormatError, match="DCM cannot carry the 4-D value block 'B4'"):
        dumps(cal, "dcm")
    with pytest.raises(FormatError, match="CSV cannot carry the 4-D value block 'B4'"):
        dumps(cal, "csv")
