"""JSON calibration data: a versioned schema, floats exact.

Schema (``"format": "hil-calibrate/caldata"``, ``"version": 1``)::

    {
     "format": "hil-calibrate/caldata",
     "version": 1,
     "provenance": {"campaign": "demo", ...},
     "functions": {"AirPath": {"version": "1.0", "description": "Air path set-points"}},
     "labels": [
      {"name": "SOI_Main_KF", "kind": "map", "value": [[2.0, 3.5], [1.0, 2.5]],
       "unit": "degCA", "long_name": "", "function": "", "display_name": "", "fixed": false,
       "variant": "", "x": {"values": [1000.0, 2000.0], "unit": "rpm", "name": null},
       "y": {"values": [50.0, 150.0], "unit": "Nm", "name": null}},
      ...
     ]
    }

``value`` is a number (value), a string (text, or the verbal value of a value),
``true``/``false`` (boolean), a list (value block, curve, axis) or a list of rows (2-D value
block, map: one row per y breakpoint); lists hold numbers, or all strings (text rows, text
axes). Optional top-level ``module_header`` (list of ``[key, text]``) and
``variant_criteria`` (criterion -> list of values) carry the DCM file header blocks. ``x`` and
``y`` appear only for curves (x) and maps (x and y). Keys other than ``name``, ``kind`` and
``value`` are optional on reading (defaults: empty string, ``false``, ``null``). Floats are
written with ``repr`` (what :mod:`json` does), so a round trip is bit-exact; NaN and infinity
are rejected. Errors are :class:`~plant.errors.FormatError` with the JSON path of the problem.
"""

from __future__ import annotations

import json
import logging
from typing import Any

import numpy as np

from plant.ecu.caldata import Axis, CalibrationData, Label
from plant.ecu.formats._common import gc_paused
from plant.errors import ConfigError, FormatError

log = logging.getLogger(__name__)

NAME = "json"
SUFFIXES = (".json",)
KINDS = ("value", "text", "boolean", "value_block", "curve", "map", "axis")

FORMAT_ID = "hil-calibrate/caldata"
VERSION = 1

_LABEL_KEYS = {
    "name",
    "kind",
    "value",
    "unit",
    "long_name",
    "function",
    "display_name",
    "fixed",
    "variant",
    "x",
    "y",
}
_AXIS_KEYS = {"values", "unit", "name"}


def _axis_obj(ax: Axis) -> dict[str, Any]:
    return {"values": ax.values.tolist(), "unit": ax.unit, "name": ax.name}


def label_to_obj(label: Label) -> dict[str, Any]:
    """A label as a JSON-ready dict (the schema's label object)."""
    v = label.value
    obj: dict[str, Any] = {
        "name": label.name,
        "kind": label.kind,
        "value": v.tolist() if isinstance(v, np.ndarray) else v,
        "unit": label.unit,
        "long_name": label.long_name,
        "function": label.function,
        "display_name": label.display_name,
        "fixed": label.fixed,
        "variant": label.variant,
    }
    if label.x is not None:
        obj["x"] = _axis_obj(label.x)
    if label.y is not None:
        obj["y"] = _axis_obj(label.y)
    return obj


def to_obj(cal: CalibrationData) -> dict[str, Any]:
    """``cal`` as a JSON-ready dict."""
    doc: dict[str, Any] = {
        "format": FORMAT_ID,
        "version": VERSION,
        "provenance": dict(cal.provenance),
        "functions": {n: {"version": v, "description": d} for n, (v, d) in cal.functions.items()},
    }
    if cal.module_header:
        doc["module_header"] = [list(kv) for kv in cal.module_header]
    if cal.variant_criteria:
        doc["variant_criteria"] = {k: list(v) for k, v in cal.variant_criteria.items()}
    doc["labels"] = [label_to_obj(lab) for lab in cal]
    return doc


def dumps(cal: CalibrationData) -> str:
    """Write ``cal`` as JSON (one label per line)."""
    enc = json.JSONEncoder(ensure_ascii=False, allow_nan=False, separators=(", ", ": "))
    head = {k: v for k, v in to_obj(cal).items() if k != "labels"}
    lines = ["{"]
    for k, v in head.items():
        lines.append(f" {enc.encode(k)}: {enc.encode(v)},")
    labels = [enc.encode(label_to_obj(lab)) for lab in cal]
    if labels:
        lines.append(' "labels": [')
        lines.append(",\n".join(f"  {s}" for s in labels))
        lines.append(" ]")
    else:
        lines.append(' "labels": []')
    lines.append("}")
    return "\n".join(lines) + "\n"


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not allowed")


def _str(obj: dict[str, Any], key: str, where: str, source: str | None, default: str = "") -> str:
    v = obj.get(key, default)
    if not isinstance(v, str):
        raise FormatError(
            f"must be a string, got {type(v).__name__}", path=source, element=f"{where}.{key}"
        )
    return v


def _axis_from(obj: Any, where: str, source: str | None) -> Axis:
    if not isinstance(obj, dict):
        raise FormatError("axis must be an object", path=source, element=where)
    extra = set(obj) - _AXIS_KEYS
    if extra:
        raise FormatError(f"unknown key(s) {sorted(extra)}", path=source, element=where)
    if "values" not in obj:
        raise FormatError("missing 'values'", path=source, element=where)
    name = obj.get("name")
    if name is not None and not isinstance(name, str):
        raise FormatError(
            "axis name must be a string or null", path=source, element=f"{where}.name"
        )
    try:
        return Axis(
            _numbers(obj["values"], f"{where}.values", source),
            _str(obj, "unit", where, source),
            name,
        )
    except ConfigError as exc:
        raise FormatError(str(exc), path=source, element=where) from None


def _numbers(v: Any, where: str, source: str | None) -> Any:
    """Check a (nested) list holds only numbers (no bools, strings, nulls)."""
    if isinstance(v, list):
        for i, item in enumerate(v):
            if isinstance(item, list):
                _numbers(item, f"{where}[{i}]", source)
            elif isinstance(item, str):
                continue  # text rows / text axes: Label refuses a mix of texts and numbers
            elif isinstance(item, bool) or not isinstance(item, int | float):
                raise FormatError(
                    f"expected a number, got {item!r}", path=source, element=f"{where}[{i}]"
                )
        return v
    raise FormatError(
        f"expected a list of numbers, got {type(v).__name__}", path=source, element=where
    )


def label_from_obj(obj: Any, where: str = "label", source: str | None = None) -> Label:
    """Build a :class:`Label` from a schema label object (FormatError with the path)."""
    if not isinstance(obj, dict):
        raise FormatError("label must be an object", path=source, element=where)
    extra = set(obj) - _LABEL_KEYS
    if extra:
        raise FormatError(f"unknown key(s) {sorted(extra)}", path=source, element=where)
    for key in ("name", "kind", "value"):
        if key not in obj:
            raise FormatError(f"missing {key!r}", path=source, element=where)
    name = obj["name"]
    kind = obj["kind"]
    if isinstance(name, str):
        where = f"{where}({name})"
    value = obj["value"]
    if kind in ("value_block", "curve", "map", "axis"):
        value = _numbers(value, f"{where}.value", source) if _ragged_ok(value) else value
    fixed = obj.get("fixed", False)
    if not isinstance(fixed, bool):
        raise FormatError("fixed must be true or false", path=source, element=f"{where}.fixed")
    try:
        return Label(
            name,
            kind,
            value,
            x=_axis_from(obj["x"], f"{where}.x", source) if obj.get("x") is not None else None,
            y=_axis_from(obj["y"], f"{where}.y", source) if obj.get("y") is not None else None,
            unit=_str(obj, "unit", where, source),
            long_name=_str(obj, "long_name", where, source),
            function=_str(obj, "function", where, source),
            display_name=_str(obj, "display_name", where, source),
            fixed=fixed,
            variant=_str(obj, "variant", where, source),
        )
    except ConfigError as exc:
        raise FormatError(str(exc), path=source, element=where) from None


def _ragged_ok(value: Any) -> bool:
    """True if ``value`` is a list whose rows (if any) all have the same length."""
    if not isinstance(value, list):
        return False
    if value and all(isinstance(r, list) for r in value):
        return len({len(r) for r in value}) == 1
    return True


def from_obj(doc: Any, source: str | None = None) -> CalibrationData:
    """Build :class:`CalibrationData` from a parsed JSON document."""
    if not isinstance(doc, dict):
        raise FormatError("top level must be an object", path=source, element="$")
    if doc.get("format") != FORMAT_ID:
        raise FormatError(
            f"not calibration data: 'format' must be {FORMAT_ID!r}, got {doc.get('format')!r}",
            path=source,
            element="$.format",
        )
    version = doc.get("version")
    if version != VERSION:
        raise FormatError(
            f"unsupported schema version {version!r} (this reader knows {VERSION})",
            path=source,
            element="$.version",
        )
    extra = set(doc) - {
        "format",
        "version",
        "provenance",
        "functions",
        "labels",
        "module_header",
        "variant_criteria",
    }
    if extra:
        raise FormatError(f"unknown key(s) {sorted(extra)}", path=source, element="$")
    cal = CalibrationData()
    prov = doc.get("provenance", {})
    if not isinstance(prov, dict):
        raise FormatError("must be an object", path=source, element="$.provenance")
    for k, v in prov.items():
        try:
            cal.set_provenance(k, v)
        except ConfigError as exc:
            raise FormatError(str(exc), path=source, element=f"$.provenance.{k}") from None
    funcs = doc.get("functions", {})
    if not isinstance(funcs, dict):
        raise FormatError("must be an object", path=source, element="$.functions")
    for k, spec in funcs.items():
        where = f"$.functions.{k}"
        if not isinstance(spec, dict) or set(spec) - {"version", "description"}:
            raise FormatError(
                "must be an object with 'version' and 'description'", path=source, element=where
            )
        try:
            cal.add_function(
                k, _str(spec, "version", where, source), _str(spec, "description", where, source)
            )
        except ConfigError as exc:
            raise FormatError(str(exc), path=source, element=where) from None
    _header_blocks(cal, doc, source)
    labels = doc.get("labels", [])
    if not isinstance(labels, list):
        raise FormatError("must be a list", path=source, element="$.labels")
    for i, obj in enumerate(labels):
        where = f"$.labels[{i}]"
        label = label_from_obj(obj, where, source)
        try:
            cal.add(label)
        except ConfigError as exc:
            raise FormatError(str(exc), path=source, element=where) from None
    return cal


def _header_blocks(cal: CalibrationData, doc: dict[str, Any], source: str | None) -> None:
    head = doc.get("module_header", [])
    crits = doc.get("variant_criteria", {})
    try:
        if not isinstance(head, list):
            raise ConfigError("must be a list of [key, text]")
        for i, kv in enumerate(head):
            if not (isinstance(kv, list) and len(kv) == 2 and all(isinstance(t, str) for t in kv)):
                raise ConfigError(f"entry {i} must be [key, text]")
            cal.add_module_header(kv[0], kv[1])
    except ConfigError as exc:
        raise FormatError(str(exc), path=source, element="$.module_header") from None
    try:
        if not isinstance(crits, dict):
            raise ConfigError("must be an object: criterion -> list of values")
        for k, vals in crits.items():
            if not isinstance(vals, list):
                raise ConfigError(f"criterion {k!r}: values must be a list")
            cal.add_variant_criterion(k, vals)
    except ConfigError as exc:
        raise FormatError(str(exc), path=source, element="$.variant_criteria") from None


def loads(text: str, source: str | None = None) -> CalibrationData:
    """Read JSON calibration data.

    Raises
    ------
    FormatError
        Invalid JSON (with the line), a foreign or newer document, or a bad label (with the
        JSON path, e.g. ``$.labels[3](SOI_Main_KF).x``).
    """
    with gc_paused():
        try:
            doc = json.loads(text, parse_constant=_reject_constant)
        except json.JSONDecodeError as exc:
            raise FormatError(
                f"invalid JSON: {exc.msg} (column {exc.colno})", path=source, line=exc.lineno
            ) from None
        except ValueError as exc:
            raise FormatError(f"invalid JSON: {exc}", path=source) from None
        return from_obj(doc, source)
