"""CSV calibration data: one long-format table that carries every label kind.

Columns (the header row is required, in this order)::

    label,kind,role,i,j,value,unit,axis

One row per number (or per text, or per attribute):

==============  =========================  ===================================================
``kind``        ``role``                   meaning of the row
==============  =========================  ===================================================
``function``    ``version``/``description``  ``label`` is a function name (both rows written)
``provenance``  ``value``                  ``label`` is the key, ``value`` the text
any label kind  ``value``                  one value: ``i`` (and ``j``) index it; ``unit`` is
                                           the label's unit
curve, map      ``x`` / ``y``              breakpoint ``i`` of the x / y axis; ``unit`` is the
                                           axis unit, ``axis`` the shared-axis name (or empty)
any label kind  ``long_name``, ``function``,  an attribute; ``value`` is its text
                ``display_name``,
                ``variant``, ``fixed``
==============  =========================  ===================================================

Indices: a value, text or boolean has empty ``i`` and ``j``; a 1-D value block, curve or axis
uses ``i`` only; a 2-D value block and a map use ``i`` = row (the y index of a map) and ``j`` =
column (the x index). Numbers are written with ``repr`` (exact round trip); booleans as
``true``/``false``. The rows of a label are contiguous; the order of the rows inside a label
is free on reading. Errors are :class:`~plant.errors.FormatError` with the line number.

Example (a 2 x 2 map)::

    label,kind,role,i,j,value,unit,axis
    SOI_Main_KF,map,long_name,,,Main injection timing,,
    SOI_Main_KF,map,x,0,,1000.0,rpm,
    SOI_Main_KF,map,x,1,,2000.0,rpm,
    SOI_Main_KF,map,y,0,,50.0,Nm,
    SOI_Main_KF,map,y,1,,150.0,Nm,
    SOI_Main_KF,map,value,0,0,2.0,degCA,
    SOI_Main_KF,map,value,0,1,3.5,degCA,
    SOI_Main_KF,map,value,1,0,1.0,degCA,
    SOI_Main_KF,map,value,1,1,2.5,degCA,
"""

from __future__ import annotations

import csv
import io
import logging
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from plant.ecu.caldata import KINDS as LABEL_KINDS
from plant.ecu.caldata import Axis, CalibrationData, Label
from plant.ecu.formats._common import gc_paused, parse_float
from plant.errors import ConfigError, FormatError

log = logging.getLogger(__name__)

NAME = "csv"
SUFFIXES = (".csv",)
KINDS = ("value", "text", "boolean", "value_block", "curve", "map", "axis")

HEADER = ["label", "kind", "role", "i", "j", "value", "unit", "axis"]
_ATTR_ROLES = ("long_name", "function", "display_name", "variant", "fixed")


class _Writer:
    """csv.writer with LF line ends that also quotes a field holding a lone CR.

    (The csv module quotes only the characters of its line terminator; a CR inside an unquoted
    field would read back as a line break.)
    """

    def __init__(self, buf: io.StringIO) -> None:
        self._plain = csv.writer(buf, lineterminator="\n")
        self._quoted = csv.writer(buf, lineterminator="\n", quoting=csv.QUOTE_ALL)

    def writerow(self, row: list) -> None:
        if any("\r" in f for f in row if isinstance(f, str)):
            self._quoted.writerow(row)
        else:
            self._plain.writerow(row)

    def writerows(self, rows: Iterable[list]) -> None:
        for row in rows:
            self.writerow(row)


def dumps(cal: CalibrationData) -> str:
    """Write ``cal`` as long-format CSV."""
    buf = io.StringIO()
    w = _Writer(buf)
    w.writerow(HEADER)
    for name, (version, desc) in cal.functions.items():
        w.writerow([name, "function", "version", "", "", version, "", ""])
        w.writerow([name, "function", "description", "", "", desc, "", ""])
    for key, val in cal.provenance.items():
        w.writerow([key, "provenance", "value", "", "", val, "", ""])
    rows = w.writerows
    if cal.module_header or cal.variant_criteria:
        raise FormatError(
            "CSV cannot carry the DCM module header (MODULKOPF) or the variant coding "
            "(VARIANTENKODIERUNG); write dcm, cdfx or json"
        )
    for lab in cal:
        n, k = lab.name, lab.kind
        if k == "value_block" and np.ndim(lab.value) > 2:
            raise FormatError(
                f"CSV cannot carry the {np.ndim(lab.value)}-D value block {n!r} (i, j "
                "indices only); write cdfx or json"
            )
        if (lab.is_text and k != "text") or any(
            a is not None and a.is_text for a in (lab.x, lab.y)
        ):
            raise FormatError(
                f"CSV cannot carry the text values or text axis of label {n!r} ({k}); "
                "write dcm, cdfx or json"
            )
        for role in _ATTR_ROLES:
            v = getattr(lab, role)
            if v:
                w.writerow([n, k, role, "", "", "true" if v is True else v, "", ""])
        for role, ax in (("x", lab.x), ("y", lab.y)):
            if ax is not None:
                an = ax.name or ""
                rows(
                    [n, k, role, i, "", repr(v), ax.unit, an]
                    for i, v in enumerate(ax.values.tolist())
                )
        v = lab.value
        u = lab.unit
        if k == "value":
            w.writerow([n, k, "value", "", "", repr(v), u, ""])
        elif k == "text":
            w.writerow([n, k, "value", "", "", v, u, ""])
        elif k == "boolean":
            w.writerow([n, k, "value", "", "", "true" if v else "false", u, ""])
        else:
            arr = np.asarray(v)
            if arr.ndim == 1:
                rows([n, k, "value", i, "", repr(x), u, ""] for i, x in enumerate(arr.tolist()))
            else:
                rows(
                    [n, k, "value", i, j, repr(x), u, ""]
                    for i, row in enumerate(arr.tolist())
                    for j, x in enumerate(row)
                )
    return buf.getvalue()


@dataclass
class _Acc:
    name: str
    kind: str
    line: int
    attrs: dict[str, str] = field(default_factory=dict)
    axes: dict[str, dict[int, float]] = field(default_factory=lambda: {"x": {}, "y": {}})
    axis_meta: dict[str, tuple[str, str]] = field(default_factory=dict)
    values: dict[tuple[int, ...], str] = field(default_factory=dict)
    unit: str | None = None
    ndim: int | None = None


def _index(tok: str, what: str, source: str | None, ln: int) -> int:
    if not tok.isdigit():
        raise FormatError(
            f"bad index {what} = {tok!r} (a non-negative integer is needed)", path=source, line=ln
        )
    return int(tok)


def _grid(
    values: dict[tuple[int, ...], str], ndim: int, what: str, source: str | None, ln: int
) -> tuple[int, ...]:
    if ndim == 0:
        return ()
    if ndim == 1:
        n = max(k[0] for k in values) + 1
        if len(values) != n:
            missing = sorted(set(range(n)) - {k[0] for k in values})[:5]
            raise FormatError(f"{what}: missing value index(es) {missing}", path=source, line=ln)
        return (n,)
    nr = max(k[0] for k in values) + 1
    nc = max(k[1] for k in values) + 1
    if len(values) != nr * nc:
        missing = sorted({(a, b) for a in range(nr) for b in range(nc)} - set(values))[:5]
        raise FormatError(
            f"{what}: the (i, j) grid {nr} x {nc} is incomplete; missing {missing}",
            path=source,
            line=ln,
        )
    return (nr, nc)


def _finish(acc: _Acc, cal: CalibrationData, source: str | None) -> None:
    n, k, ln = acc.name, acc.kind, acc.line
    what = f"label {n!r}"
    if not acc.values:
        raise FormatError(f"{what} has no value rows", path=source, line=ln)
    ndim = acc.ndim or 0
    shape = _grid(acc.values, ndim, what, source, ln)
    kw: dict[str, object] = {}
    for role in ("long_name", "function", "display_name", "variant"):
        kw[role] = acc.attrs.get(role, "")
    fixed = acc.attrs.get("fixed", "false")
    if fixed not in ("true", "false"):
        raise FormatError(
            f"{what}: fixed must be true or false, got {fixed!r}", path=source, line=ln
        )
    kw["fixed"] = fixed == "true"
    axes: dict[str, Axis | None] = {"x": None, "y": None}
    try:
        for role in ("x", "y"):
            pts = acc.axes[role]
            if pts:
                (nx,) = _grid({(i,): "" for i in pts}, 1, f"{what} {role} axis", source, ln)
                unit, name = acc.axis_meta[role]
                axes[role] = Axis(np.array([pts[i] for i in range(nx)]), unit, name or None)
        if k == "value":
            if shape != ():
                raise FormatError(
                    f"{what}: a value takes one row without indices", path=source, line=ln
                )
            value: object = parse_float(acc.values[()], path=source, line=ln)
        elif k == "text":
            if shape != ():
                raise FormatError(
                    f"{what}: a text takes one row without indices", path=source, line=ln
                )
            value = acc.values[()]
        elif k == "boolean":
            b = acc.values.get(())
            if shape != () or b not in ("true", "false"):
                raise FormatError(
                    f"{what}: a boolean takes one row 'true' or 'false'", path=source, line=ln
                )
            value = b == "true"
        else:
            flat = np.empty(shape, dtype=float)
            for idx, tok in acc.values.items():
                flat[idx] = parse_float(tok, path=source, line=ln)
            value = flat
        label = Label(
            n,
            k,
            value,
            x=axes["x"],
            y=axes["y"],
            unit=acc.unit or "",  # type: ignore[arg-type]
            **kw,
        )  # type: ignore[arg-type]
        cal.add(label)
    except ConfigError as exc:
        raise FormatError(str(exc), path=source, line=ln) from None


def loads(text: str, source: str | None = None) -> CalibrationData:
    """Read long-format CSV calibration data.

    Raises
    ------
    FormatError
        Wrong header, unknown kind or role, bad number or index, duplicate or missing
        indices, rows of a label not contiguous; with the line number.
    """
    with gc_paused():
        return _loads(text, source)


def _loads(text: str, source: str | None) -> CalibrationData:
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(reader)
    except StopIteration:
        raise FormatError("empty file (the header row is missing)", path=source, line=1) from None
    except csv.Error as exc:
        raise FormatError(f"bad CSV: {exc}", path=source, line=1) from None
    if header != HEADER:
        raise FormatError(
            f"header must be {','.join(HEADER)}; got {','.join(header)}", path=source, line=1
        )
    cal = CalibrationData()
    acc: _Acc | None = None
    done: set[str] = set()
    funcs: dict[str, dict[str, str]] = {}
    try:
        for row in reader:
            ln = reader.line_num
            if not row:
                continue
            if len(row) != len(HEADER):
                raise FormatError(
                    f"expected {len(HEADER)} columns, got {len(row)}", path=source, line=ln
                )
            name, kind, role, i, j, value, unit, axis = row
            if kind in ("function", "provenance"):
                if acc is not None:
                    raise FormatError(
                        f"{kind} rows must come before the labels", path=source, line=ln
                    )
                try:
                    if kind == "provenance":
                        if role != "value":
                            raise FormatError(
                                f"provenance rows have role 'value', got {role!r}",
                                path=source,
                                line=ln,
                            )
                        cal.set_provenance(name, value)
                    else:
                        if role not in ("version", "description"):
                            raise FormatError(
                                f"function rows have role 'version' or 'description', got {role!r}",
                                path=source,
                                line=ln,
                            )
                        funcs.setdefault(name, {})[role] = value
                        spec = funcs[name]
                        cal.add_function(name, spec.get("version", ""), spec.get("description", ""))
                except ConfigError as exc:
                    raise FormatError(str(exc), path=source, line=ln) from None
                continue
            if kind not in LABEL_KINDS:
                raise FormatError(
                    f"unknown kind {kind!r}; valid: function, provenance, {', '.join(LABEL_KINDS)}",
                    path=source,
                    line=ln,
                )
            if acc is None or acc.name != name:
                if acc is not None:
                    _finish(acc, cal, source)
                    done.add(acc.name)
                if name in done:
                    raise FormatError(
                        f"rows of label {name!r} are not contiguous", path=source, line=ln
                    )
                acc = _Acc(name, kind, ln)
            elif acc.kind != kind:
                raise FormatError(
                    f"label {name!r} changes kind from {acc.kind!r} to {kind!r}",
                    path=source,
                    line=ln,
                )
            _row(acc, role, i, j, value, unit, axis, source, ln)
    except csv.Error as exc:
        raise FormatError(f"bad CSV: {exc}", path=source, line=reader.line_num) from None
    if acc is not None:
        _finish(acc, cal, source)
    return cal


def _row(
    acc: _Acc,
    role: str,
    i: str,
    j: str,
    value: str,
    unit: str,
    axis: str,
    source: str | None,
    ln: int,
) -> None:
    where = f"label {acc.name!r}"
    if role in _ATTR_ROLES:
        if role in acc.attrs:
            raise FormatError(f"{where}: {role} given twice", path=source, line=ln)
        acc.attrs[role] = value
    elif role in ("x", "y"):
        if acc.kind not in ("curve", "map") or (role == "y" and acc.kind != "map"):
            raise FormatError(f"{where}: a {acc.kind} has no {role} axis", path=source, line=ln)
        idx = _index(i, "i", source, ln)
        if j:
            raise FormatError(f"{where}: axis rows take no j index", path=source, line=ln)
        meta = (unit, axis)
        if acc.axis_meta.setdefault(role, meta) != meta:
            raise FormatError(
                f"{where}: {role} axis unit/name differ between rows", path=source, line=ln
            )
        if idx in acc.axes[role]:
            raise FormatError(f"{where}: {role}[{idx}] given twice", path=source, line=ln)
        acc.axes[role][idx] = parse_float(value, path=source, line=ln)
    elif role == "value":
        if axis:
            raise FormatError(
                f"{where}: the axis column is only for x/y rows", path=source, line=ln
            )
        key: tuple[int, ...] = ()
        if i:
            key = (_index(i, "i", source, ln),)
            if j:
                key = (*key, _index(j, "j", source, ln))
        elif j:
            raise FormatError(f"{where}: j without i", path=source, line=ln)
        if acc.ndim is None:
            acc.ndim = len(key)
        elif acc.ndim != len(key):
            raise FormatError(
                f"{where}: value rows mix {acc.ndim} and {len(key)} indices", path=source, line=ln
            )
        if acc.unit is None:
            acc.unit = unit
        elif acc.unit != unit:
            raise FormatError(
                f"{where}: unit {unit!r} differs from {acc.unit!r} of its earlier rows",
                path=source,
                line=ln,
            )
        if key in acc.values:
            raise FormatError(f"{where}: value{list(key)} given twice", path=source, line=ln)
        acc.values[key] = value
    else:
        raise FormatError(
            f"{where}: unknown role {role!r}; valid: value, x, y, {', '.join(_ATTR_ROLES)}",
            path=source,
            line=ln,
        )
