"""Lossless round trip in every format: property tests, every kind, 50 000 labels, files."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from plant.ecu.caldata import Axis, CalibrationData, Label
from plant.ecu.formats import (
    FORMATS,
    codec,
    dump_file,
    dumps,
    format_for_path,
    load_file,
    loads,
)
from plant.errors import FormatError, UnknownNameError

FMTS = sorted(FORMATS)

# -- strategies --------------------------------------------------------------------------------
names = st.from_regex(r"[A-Za-z_][A-Za-z0-9_.]{0,10}", fullmatch=True)
floats = st.floats(allow_nan=False, allow_infinity=False)
# text XML 1.0 can carry (CDFX refuses the rest, see test_caldata_cdfx)
texts = st.text(
    st.characters(
        blacklist_categories=("Cs",),
        blacklist_characters="".join(
            [chr(c) for c in range(32) if c not in (9, 10, 13)] + ["\ufffe", "\uffff"]
        ),
    ),
    max_size=20,
)
line_texts = texts.filter(lambda s: "\n" not in s and "\r" not in s)
variants = st.lists(
    st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,5}=[!#-~]{0,5}[!#-+\--~]", fullmatch=True), max_size=2
).map(" ".join)


@st.composite
def axes(draw, n: int | None = None, shared: str | None = None) -> Axis:
    size = n if n is not None else draw(st.integers(1, 7))
    start = draw(st.floats(-1e6, 1e6))
    steps = draw(st.lists(st.floats(1e-3, 1e4), min_size=size - 1, max_size=size - 1))
    values = np.cumsum([start, *steps])
    if np.any(np.diff(values) <= 0):  # rounding can merge points; make them distinct
        values = np.arange(size, dtype=float)
    return Axis(values, draw(line_texts), shared)


@st.composite
def labels(draw, name: str) -> Label:
    kind = draw(
        st.sampled_from(["value", "text", "boolean", "value_block", "curve", "map", "axis"])
    )
    common = {
        "long_name": draw(texts),
        "display_name": draw(texts),
        "function": draw(st.one_of(st.just(""), names)),
        "variant": draw(variants),
        "unit": draw(line_texts),
    }
    if kind == "value":
        return Label(name, kind, draw(floats), **common)
    if kind == "text":
        return Label(name, kind, draw(texts), **common)
    if kind == "boolean":
        return Label(name, kind, draw(st.booleans()), **common)
    if kind == "value_block":
        shape = draw(
            st.sampled_from(
                [(draw(st.integers(1, 8)),), (draw(st.integers(1, 4)), draw(st.integers(1, 4)))]
            )
        )
        vals = draw(st.lists(floats, min_size=int(np.prod(shape)), max_size=int(np.prod(shape))))
        return Label(name, kind, np.reshape(vals, shape), **common)
    if kind == "axis":
        ax = draw(axes())
        return Label(name, kind, ax.values, **common)
    fixed = draw(st.booleans())
    x = draw(axes())
    if kind == "curve":
        vals = draw(st.lists(floats, min_size=len(x), max_size=len(x)))
        return Label(name, kind, vals, x=x, fixed=fixed, **common)
    y = draw(axes())
    vals = draw(st.lists(floats, min_size=len(x) * len(y), max_size=len(x) * len(y)))
    return Label(name, kind, np.reshape(vals, (len(y), len(x))), x=x, y=y, fixed=fixed, **common)


@st.composite
def calibrations(draw, allow_boolean: bool = True) -> CalibrationData:
    label_names = draw(st.lists(names, min_size=0, max_size=6, unique=True))
    cal = CalibrationData()
    for fn in draw(st.lists(names, max_size=2, unique=True)):
        cal.add_function(fn, draw(line_texts), draw(line_texts))
    for key in draw(st.lists(names, max_size=3, unique=True)):
        cal.set_provenance(key, draw(texts))
    for n in label_names:
        lab = draw(labels(n))
        if lab.kind == "boolean" and not allow_boolean:
            continue
        cal.add(lab)
    # a shared axis and its users
    if draw(st.booleans()):
        ax_name = "SharedAx_" + draw(st.from_regex(r"[a-z]{1,4}", fullmatch=True))
        ax = draw(axes(shared=ax_name))
        if draw(st.booleans()):
            cal.add(Label(ax_name, "axis", ax.values, unit=ax.unit))
        cal.add(Label("SharedCurve_", "curve", np.arange(len(ax), dtype=float), x=ax))
        y = draw(axes())
        cal.add(Label("SharedMap_", "map", np.zeros((len(ax), len(y))), x=y, y=ax))
    return cal


# -- properties --------------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", FMTS)
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_round_trip_property(fmt: str, data: st.DataObject) -> None:
    cal = data.draw(calibrations(allow_boolean=fmt != "dcm"))
    text = dumps(cal, fmt)
    back = loads(text, fmt)
    assert back.equals(cal), back.differences(cal)
    assert dumps(back, fmt) == text  # the writer is deterministic


@pytest.mark.parametrize("fmt", ["dcm", "csv", "json"])
def test_control_characters_carried_where_possible(fmt: str) -> None:
    cal = CalibrationData([CalibrationData.text_label("T", "bell\x07 \x00 \u2028 \x85 end")])
    assert loads(dumps(cal, fmt), fmt).equals(cal)


@pytest.mark.parametrize("fmt", FMTS)
def test_every_kind_round_trip(fmt: str, every_kind: CalibrationData) -> None:
    cal = every_kind
    if fmt == "dcm":
        with pytest.raises(FormatError, match="'DPF_Active' of kind 'boolean'"):
            dumps(cal, fmt)
        cal = CalibrationData(
            [lab for lab in cal if lab.kind != "boolean"],
            functions=cal.functions,
            provenance=cal.provenance,
        )
    back = loads(dumps(cal, fmt), fmt)
    assert back.equals(cal), back.differences(cal)


def many_labels(n: int) -> CalibrationData:
    rng = np.random.default_rng(7)
    cal = CalibrationData(provenance={"campaign": "big"})
    x = np.arange(8.0) * 500 + 500
    y = np.arange(6.0) * 50
    for i in range(n):
        if i % 50 == 49:
            cal.add(
                CalibrationData.map_label(
                    f"M{i}", x, y, rng.normal(size=(6, 8)), unit="degCA", x_unit="rpm", y_unit="Nm"
                )
            )
        elif i % 50 == 48:
            cal.add(CalibrationData.curve_label(f"C{i}", x, rng.normal(size=8), unit="bar"))
        else:
            cal.add(
                CalibrationData.value_label(
                    f"V{i}", float(rng.normal()), "-", long_name=f"value {i}"
                )
            )
    return cal


@pytest.fixture(scope="module")
def big() -> CalibrationData:
    return many_labels(50_000)


@pytest.mark.slow
@pytest.mark.parametrize("fmt", FMTS)
def test_fifty_thousand_labels(big: CalibrationData, fmt: str, tmp_path: Path) -> None:
    path = tmp_path / f"big{codec(fmt).SUFFIXES[0]}"
    dump_file(big, path)
    back = load_file(path)
    assert len(back) == 50_000
    assert back.equals(big), back.differences(big)[:5]


# -- registry and files ------------------------------------------------------------------------
def test_registry_and_suffixes(every_kind: CalibrationData) -> None:
    assert FMTS == ["cdfx", "csv", "dcm", "json"]
    assert [format_for_path(p) for p in ("a.DCM", "b.cdfx", "c.cdf", "d.csv", "e.json")] == [
        "dcm",
        "cdfx",
        "cdfx",
        "csv",
        "json",
    ]
    with pytest.raises(
        UnknownNameError,
        match=r"unknown calibration format 'a2l'; valid: "
        r"cdfx, csv, dcm, json",
    ):
        dumps(every_kind, "a2l")
    with pytest.raises(UnknownNameError, match=r"suffix.*'.txt'"):
        format_for_path("x.txt")


def test_dump_file_is_atomic_and_leaves_nothing_on_error(
    tmp_path: Path, every_kind: CalibrationData
) -> None:
    target = tmp_path / "cal.dcm"
    good = CalibrationData([CalibrationData.value_label("A", 1.0)])
    dump_file(good, target)
    before = target.read_bytes()
    bad = every_kind  # has a boolean: DCM cannot carry it
    with pytest.raises(FormatError):
        dump_file(bad, target)
    assert target.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["cal.dcm"]  # no temporary file left
    assert oct(target.stat().st_mode & 0o777) == oct(0o644)


def test_dump_file_missing_directory(tmp_path: Path, every_kind: CalibrationData) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        dump_file(every_kind, tmp_path / "no" / "cal.json")


def test_load_file_explicit_format_and_missing(tmp_path: Path, every_kind: CalibrationData) -> None:
    p = tmp_path / "cal.txt"
    p.write_text(dumps(every_kind, "json"))
    assert load_file(p, "json").equals(every_kind)
    with pytest.raises(FileNotFoundError):
        load_file(tmp_path / "none.dcm")
