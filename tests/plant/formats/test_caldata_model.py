"""The calibration data model: validation on construction, access, comparison."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from plant.ecu.caldata import Axis, CalibrationData, Label, LabelNotFoundError
from plant.errors import ConfigError


def _cal() -> CalibrationData:
    cal = CalibrationData(
        functions={"AirPath": ("1.0", "Air path")}, provenance={"campaign": "demo"}
    )
    cal.add(CalibrationData.value_label("EGR_Enable", 1, "-", function="AirPath"))
    cal.add(CalibrationData.axis_label("N_Ax", [1000, 2000, 3000], "rpm"))
    cal.add(
        CalibrationData.map_label(
            "SOI_Main_KF",
            Axis([1000, 2000, 3000], "rpm", "N_Ax"),
            [50, 150],
            [[1, 2, 3], [4, 5, 6]],
            unit="degCA",
            y_unit="Nm",
        )
    )
    cal.add(CalibrationData.curve_label("Rail_CL", [1, 2], [500, 900], unit="bar"))
    return cal


@pytest.mark.parametrize(
    "values", [[1, 1, 2], [3, 2, 4], [], [[1, 2]], [1, np.nan], [1, np.inf], ["a", "a"], [1, "a"]]
)
def test_axis_rejects_bad_breakpoints(values: list) -> None:
    with pytest.raises(ConfigError):
        Axis(values)


def test_axis_monotony_decreasing_and_text() -> None:
    assert Axis([1, 2, 3]).monotony == "increasing"
    dec = Axis([90.0, 40.0, -20.0], "degC")  # ASAP2 MONOTONY STRICT_DECREASE
    assert dec.monotony == "decreasing" and dec.values.tolist() == [90.0, 40.0, -20.0]
    txt = Axis(["Low", "Mid", "High"])
    assert txt.monotony == "text" and txt.is_text and txt.values.tolist() == ["Low", "Mid", "High"]
    assert not Axis([1, 2]).equals(Axis(["1", "2"]))


def test_text_values_and_several_functions() -> None:
    lab = Label("Mode_CL", "curve", ["off", "on"], x=Axis([0, 1]), function="A B")
    assert lab.is_text and lab.value.tolist() == ["off", "on"] and lab.functions == ("A", "B")
    verbal = Label("Gear", "value", "Neutral")
    assert verbal.is_text and verbal.value == "Neutral"
    with pytest.raises(ConfigError, match=r"all texts or all numbers|must be numbers"):
        Label("Mixed", "value_block", ["a", 1.0])


def test_axis_is_read_only_float_copy() -> None:
    src = np.array([1, 2, 3])
    ax = Axis(src, "rpm")
    src[0] = 99
    assert ax.values.dtype == float and ax.values[0] == 1.0
    with pytest.raises(ValueError):
        ax.values[0] = 5.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (
            {"kind": "map", "value": np.zeros((3, 2)), "x": Axis([1, 2]), "y": Axis([1, 2])},
            r"shape \(2, 2\) \(rows per y\), got \(3, 2\)",
        ),
        ({"kind": "curve", "value": [1, 2, 3], "x": Axis([1, 2])}, r"needs 2 values"),
        ({"kind": "curve", "value": [1, 2]}, r"needs an x axis"),
        ({"kind": "value", "value": [1, 2]}, r"must be a number"),
        ({"kind": "value", "value": True}, r"must be a number"),
        ({"kind": "value", "value": float("nan")}, r"not finite"),
        ({"kind": "value_block", "value": np.zeros((2, 0))}, r"non-empty array"),
        ({"kind": "axis", "value": [3, 1, 2]}, r"not strictly increasing"),
        ({"kind": "boolean", "value": 1}, r"True or False"),
        ({"kind": "text", "value": 5}, r"must be a string"),
        ({"kind": "value", "value": 1.0, "x": Axis([1])}, r"has no x axis"),
        ({"kind": "value", "value": 1.0, "fixed": True}, r"only a curve or a map"),
        (
            {"kind": "curve", "value": [1], "x": Axis([1], name="A"), "fixed": True},
            r"either fixed or shared",
        ),
        ({"kind": "tensor", "value": 1.0}, r"unknown kind 'tensor'"),
        ({"kind": "value", "value": 1.0, "function": "two  blanks"}, r"invalid function name"),
        ({"kind": "value", "value": 1.0, "function": "A A"}, r"repeats a name"),
        ({"kind": "value", "value": 1.0, "unit": "a\nb"}, r"unit must be one line"),
    ],
)
def test_label_validates_on_construction(kwargs: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        Label("L", **kwargs)


def test_label_name_must_be_identifier() -> None:
    with pytest.raises(ConfigError, match="invalid label name"):
        Label("has space", "value", 1.0)


def test_access_and_close_matches() -> None:
    cal = _cal()
    assert len(cal) == 4 and "SOI_Main_KF" in cal and "nope" not in cal
    assert cal.names() == ["EGR_Enable", "N_Ax", "SOI_Main_KF", "Rail_CL"]
    assert [lab.name for lab in cal] == cal.names()
    assert cal.map("SOI_Main_KF").value.shape == (2, 3)
    assert cal.curve("Rail_CL").unit == "bar"
    assert cal.value("EGR_Enable") == 1.0
    with pytest.raises(KeyError) as info:
        cal["SOI_Main_K"]
    assert isinstance(info.value, LabelNotFoundError)
    assert "close matches: SOI_Main_KF" in str(info.value)
    with pytest.raises(ConfigError, match="is a curve, not a map"):
        cal.map("Rail_CL")


def test_duplicate_label_rejected() -> None:
    cal = _cal()
    with pytest.raises(ConfigError, match="duplicate label 'Rail_CL'"):
        cal.add(CalibrationData.value_label("Rail_CL", 1.0))


def test_shared_axis_consistency_both_orders() -> None:
    cal = _cal()
    with pytest.raises(ConfigError, match="breakpoints of shared axis 'N_Ax' differ"):
        cal.add(
            CalibrationData.curve_label("C", Axis([1000, 2000, 3500], "rpm", "N_Ax"), [1, 2, 3])
        )
    with pytest.raises(ConfigError, match="unit 'krpm' of shared axis"):
        cal.add(
            CalibrationData.curve_label("C", Axis([1000, 2000, 3000], "krpm", "N_Ax"), [1, 2, 3])
        )
    # users first, axis label later
    cal2 = CalibrationData()
    cal2.add(CalibrationData.curve_label("C", Axis([1, 2], "", "Ax"), [1, 2]))
    with pytest.raises(ConfigError, match="shared axis 'Ax' differ"):
        cal2.add(CalibrationData.axis_label("Ax", [1, 3]))
    with pytest.raises(ConfigError, match="differs from the one label 'C' uses"):
        cal2.add(CalibrationData.curve_label("D", Axis([1, 5], "", "Ax"), [1, 2]))
    with pytest.raises(ConfigError, match="'C' uses it as its shared axis"):
        cal2.add(CalibrationData.value_label("Ax", 1.0))
    cal3 = CalibrationData([CalibrationData.value_label("Ax", 1.0)])
    with pytest.raises(ConfigError, match="is a value, not an axis"):
        cal3.add(CalibrationData.curve_label("E", Axis([1, 2], "", "Ax"), [1, 2]))


def test_equals_is_exact() -> None:
    a, b = _cal(), copy.deepcopy(_cal())
    assert a.equals(b) and a == b and not a.differences(b)
    b["SOI_Main_KF"].unit = "deg"
    assert not a.equals(b)
    assert a.differences(b) == ["SOI_Main_KF.unit: 'degCA' != 'deg'"]
    c = _cal()
    c.provenance["campaign"] = "other"
    assert not a.equals(c)
    d = _cal()
    d.functions["AirPath"] = ("1.1", "Air path")
    assert not a.equals(d)
    e = _cal()
    e["Rail_CL"].value = np.array([500, 900.0000000000001])
    assert not a.equals(e) and "Rail_CL.value" in a.differences(e)[0]


def test_equals_order_matters() -> None:
    x = CalibrationData([CalibrationData.value_label("A", 1), CalibrationData.value_label("B", 2)])
    y = CalibrationData([CalibrationData.value_label("B", 2), CalibrationData.value_label("A", 1)])
    assert not x.equals(y) and x.differences(y) == ["label order differs"]


def test_function_and_provenance_validation() -> None:
    cal = CalibrationData()
    with pytest.raises(ConfigError, match="one-line"):
        cal.add_function("F", "1.0", "two\nlines")
    with pytest.raises(ConfigError, match="must be a string"):
        cal.set_provenance("seed", 3)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="invalid provenance key"):
        cal.set_provenance("a b", "x")


def test_value_stored_read_only() -> None:
    lab = CalibrationData.block_label("B", [1.0, 2.0])
    with pytest.raises(ValueError):
        lab.value[0] = 3.0  # type: ignore[index]
