"""ASAM CDF 2.0 (``.cdfx``, MSRSW DTD, ``CATEGORY`` ``CDF20``) reader and writer.

Mapping of label kinds to ``SW-INSTANCE`` categories:

==============  ============  ==============================================================
label kind      CATEGORY      content
==============  ============  ==============================================================
value           VALUE         ``SW-VALUES-PHYS/V``
text            ASCII         ``SW-VALUES-PHYS/VT``
boolean         BOOLEAN       ``SW-VALUES-PHYS/V`` 1 or 0 (``true``/``false`` also read)
value_block     VAL_BLK       ``SW-ARRAYSIZE`` (nx [ny]) and ``V`` (1-D) or one ``VG`` per row
curve           CURVE         ``V`` per x; one ``SW-AXIS-CONT``
map             MAP           one ``VG`` per y breakpoint (``LABEL`` = the y value, then the
                              ``V`` of every x); two ``SW-AXIS-CONT`` (x, then y)
axis            COM_AXIS      ``SW-ARRAYSIZE`` and ``V`` in its ``SW-VALUE-CONT``
==============  ============  ==============================================================

An axis ``SW-AXIS-CONT`` has ``CATEGORY`` ``STD_AXIS``, ``FIX_AXIS`` (fixed curve or map) or
``COM_AXIS`` (shared: an ``SW-INSTANCE-REF`` names the ``COM_AXIS`` instance; the breakpoints
are written there too, so a file holding only the map still carries them). Units are
``UNIT-DISPLAY-NAME``, the description ``LONG-NAME``, the display name ``DISPLAY-NAME``, the
function ``SW-FEATURE-REF``; variant criteria (``Crit=Value``) are
``SW-VCD-CRITERION-VALUES``. Functions are ``SW-CS-COLLECTION`` entries of ``CATEGORY``
``FEATURE`` (version in ``REVISION-LABEL``, description in ``DESC``) and the provenance is a
``CS-ENTRY`` of the instance tree's ``SW-CS-HISTORY`` with one ``SD GID="key"`` per entry.

UTF-8, text escaped by :mod:`xml.etree.ElementTree`, numbers with ``repr`` (exact round
trip). The reader ignores elements it does not use (``ADMIN-DATA``, ``SW-CS-FLAGS`` ...) and
namespaces, and rejects what it cannot represent (an unknown instance category) rather than
dropping it. Errors are :class:`~plant.errors.FormatError` with the element path.
"""

from __future__ import annotations

import logging
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import numpy as np
from defusedxml import DefusedXmlException
from defusedxml.ElementTree import DefusedXMLParser

from plant.ecu.caldata import Axis, CalibrationData, Label, variant_pairs, variant_text
from plant.ecu.formats._common import (
    Skipped,
    UnsupportedContentError,
    bare_message,
    gc_paused,
    parse_float,
    parse_floats,
)
from plant.errors import ConfigError, FormatError

log = logging.getLogger(__name__)

NAME = "cdfx"
SUFFIXES = (".cdfx", ".cdf")
KINDS = ("value", "text", "boolean", "value_block", "curve", "map", "axis")

DOCTYPE = (
    '<!DOCTYPE MSRSW PUBLIC "-//ASAM//DTD CALIBRATION DATA FORMAT:V2.0.0:LAI:IAI:XML:'
    'CDF200.XSD//EN" "cdf_v2.0.0.sl.dtd">'
)
_CATEGORY = {
    "value": "VALUE",
    "text": "ASCII",
    "boolean": "BOOLEAN",
    "value_block": "VAL_BLK",
    "curve": "CURVE",
    "map": "MAP",
    "axis": "COM_AXIS",
}
_KIND = {
    **{v: k for k, v in _CATEGORY.items()},
    # read as the nearest kind (written back under the category of that kind)
    "DEPENDENT_VALUE": "value",
    "VALUE_ARRAY": "value_block",
    "CURVE_AXIS": "curve",
    "RES_AXIS": "value_block",
}
_BAD_XML_CHARS = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\ud800-\udfff\ufffe\uffff]")
#: GIDs of the special data groups (MSRSW/SDGS) carrying what CDF 2.0 has no element for.
SDG_PROVENANCE = "hil-calibrate:provenance"
SDG_FUNCTIONS = "hil-calibrate:function-descriptions"
SDG_LABEL_FUNCTIONS = "hil-calibrate:label-functions"
SDG_MODULE_HEADER = "DCM:MODULKOPF"
SDG_VARIANT_CRITERIA = "DCM:VARIANTENKODIERUNG"


# ----------------------------------------------------------------------------------- writer
# The writer emits the XML text directly (ElementTree's pure-Python serialiser is the slow part
# of a 50 000-label export): one element a line, indented one blank per level, except that a
# run of numbers (V) and the VG of a map row stay on one line. Escaping follows ElementTree's:
# & < > in text, plus " in attributes, and CR as a character reference (XML parsers turn a
# literal CR into LF).
def _esc(text: str) -> str:
    if "&" in text:
        text = text.replace("&", "&amp;")
    if "<" in text:
        text = text.replace("<", "&lt;")
    if ">" in text:
        text = text.replace(">", "&gt;")
    if "\r" in text:
        text = text.replace("\r", "&#13;")
    return text


def _esc_attr(text: str) -> str:
    text = _esc(text).replace('"', "&quot;")
    return text.replace("\n", "&#10;").replace("\t", "&#09;")


class _Out:
    """Indented XML text, one element per line (1 blank per level)."""

    __slots__ = ("cache", "depth", "lines")

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.depth = 0
        self.cache: dict[object, list[str]] = {}

    def open(self, tag: str) -> None:
        self.lines.append(f"{' ' * self.depth}<{tag}>")
        self.depth += 1

    def close(self, tag: str) -> None:
        self.depth -= 1
        self.lines.append(f"{' ' * self.depth}</{tag}>")

    def leaf(self, tag: str, text: str, attrs: str = "") -> None:
        pad = " " * self.depth
        if text:
            self.lines.append(f"{pad}<{tag}{attrs}>{_esc(text)}</{tag}>")
        else:
            self.lines.append(f"{pad}<{tag}{attrs} />")

    def values(self, tag: str, values: list, head: str = "") -> None:
        """``<tag>head<V>v</V>...</tag>`` on one line (numbers with ``repr``, texts as VT)."""
        if values and isinstance(values[0], str):
            vs = "".join([f"<VT>{_esc(v)}</VT>" for v in values])
        else:
            vs = "".join([f"<V>{v!r}</V>" for v in values])
        self.lines.append(f"{' ' * self.depth}<{tag}>{head}{vs}</{tag}>")


def _check_chars(label: str, what: str, text: str) -> None:
    m = _BAD_XML_CHARS.search(text)
    if m:
        raise FormatError(
            f"CDFX (XML 1.0) cannot carry the character {m.group(0)!r} in the {what} of {label!r}"
        )


def _axis_cont(o: _Out, ax: Axis, fixed: bool) -> None:
    o.open("SW-AXIS-CONT")
    o.leaf("CATEGORY", "COM_AXIS" if ax.name else ("FIX_AXIS" if fixed else "STD_AXIS"))
    if ax.unit:
        o.leaf("UNIT-DISPLAY-NAME", ax.unit)
    if ax.name:
        o.leaf("SW-INSTANCE-REF", ax.name)
    o.values("SW-VALUES-PHYS", ax.values.tolist())
    o.close("SW-AXIS-CONT")


def _check_label(label: Label) -> None:
    n = label.name
    for what in ("long_name", "display_name", "unit", "variant"):
        _check_chars(n, what, getattr(label, what))
    for ax in (label.x, label.y):
        if ax is not None:
            _check_chars(n, "axis unit", ax.unit)
            if ax.is_text:
                for t in ax.values.tolist():
                    _check_chars(n, "text axis", t)
    v = label.value
    if isinstance(v, str):
        _check_chars(n, "text value", v)
    elif isinstance(v, np.ndarray) and v.dtype.kind == "U":
        for t in v.ravel().tolist():
            _check_chars(n, "text value", t)


def _value_cont(o: _Out, label: Label) -> None:
    k, v = label.kind, label.value
    o.open("SW-VALUE-CONT")
    if label.unit:
        o.leaf("UNIT-DISPLAY-NAME", label.unit)
    if k in ("value_block", "axis"):
        sizes = "".join(f"<V>{s}</V>" for s in reversed(np.shape(v)))
        o.lines.append(f"{' ' * o.depth}<SW-ARRAYSIZE>{sizes}</SW-ARRAYSIZE>")
    if k == "value":
        o.values("SW-VALUES-PHYS", [v])
    elif k == "text":
        o.values("SW-VALUES-PHYS", [str(v)])
    elif k == "boolean":
        o.lines.append(f"{' ' * o.depth}<SW-VALUES-PHYS><V>{1 if v else 0}</V></SW-VALUES-PHYS>")
    else:
        arr = np.asarray(v)
        if arr.ndim == 1:
            o.values("SW-VALUES-PHYS", arr.tolist())
        else:
            o.open("SW-VALUES-PHYS")
            if k == "map" and label.y is not None:
                for yv, row in zip(label.y.values.tolist(), arr.tolist(), strict=True):
                    lab = _esc(yv) if isinstance(yv, str) else repr(yv)
                    o.values("VG", row, f"<LABEL>{lab}</LABEL>")
            else:
                _groups(o, arr.tolist())
            o.close("SW-VALUES-PHYS")
    o.close("SW-VALUE-CONT")


def _groups(o: _Out, rows: list) -> None:
    """Nested VG for a value block of 2 or more dimensions (outermost index first)."""
    for row in rows:
        if row and isinstance(row[0], list):
            o.open("VG")
            _groups(o, row)
            o.close("VG")
        else:
            o.values("VG", row)


def _history(o: _Out, entry: tuple[str, str, str] | None) -> None:
    """The change history of an instance: one CS-ENTRY (STATE, DATE, CSUS, CSTO); the same
    lines for every instance of a file, so they are built once."""
    if entry is None:
        return
    key = (entry, o.depth)
    block = o.cache.get(key)
    if block is None:
        sub = _Out()
        sub.depth = o.depth
        state, date, user = entry
        sub.open("SW-CS-HISTORY")
        sub.open("CS-ENTRY")
        sub.leaf("STATE", state)
        sub.leaf("DATE", date)
        sub.leaf("CSUS", user)
        sub.leaf("CSTO", "hil-calibrate")
        sub.close("CS-ENTRY")
        sub.close("SW-CS-HISTORY")
        block = o.cache[key] = sub.lines
    o.lines.extend(block)


def _instance(o: _Out, label: Label, entry: tuple[str, str, str] | None) -> None:
    _check_label(label)
    o.open("SW-INSTANCE")
    o.leaf("SHORT-NAME", label.name)
    if label.long_name:
        o.leaf("LONG-NAME", label.long_name)
    if label.display_name:
        o.leaf("DISPLAY-NAME", label.display_name)
    o.leaf("CATEGORY", _CATEGORY[label.kind])
    if label.function:
        o.leaf("SW-FEATURE-REF", label.functions[0])
    o.open("SW-INSTANCE-PROPS-VARIANTS")
    o.open("SW-INSTANCE-PROPS-VARIANT")
    if label.variant:
        o.open("SW-VCD-CRITERION-VALUES")
        for crit, val in variant_pairs(label.variant):
            o.open("SW-VCD-CRITERION-VALUE")
            o.leaf("SW-VCD-CRITERION-REF", crit)
            o.leaf("VT", val)
            o.close("SW-VCD-CRITERION-VALUE")
        o.close("SW-VCD-CRITERION-VALUES")
    _value_cont(o, label)
    if label.x is not None:
        o.open("SW-AXIS-CONTS")
        _axis_cont(o, label.x, label.fixed)
        if label.y is not None:
            _axis_cont(o, label.y, label.fixed)
        o.close("SW-AXIS-CONTS")
    _history(o, entry)
    o.close("SW-INSTANCE-PROPS-VARIANT")
    o.close("SW-INSTANCE-PROPS-VARIANTS")
    o.close("SW-INSTANCE")


def _sd(o: _Out, gid: str, text: str) -> None:
    o.leaf("SD", text, f' GID="{_esc_attr(gid)}"')


def _sdgs(o: _Out, cal: CalibrationData) -> None:
    """What CDF 2.0 has no element for, as special data groups under MSRSW."""
    groups: list[tuple[str, list[tuple[str, str]]]] = [
        (SDG_PROVENANCE, list(cal.provenance.items())),
        (SDG_FUNCTIONS, [(n, d) for n, (_v, d) in cal.functions.items() if d]),
        (SDG_LABEL_FUNCTIONS, [(lab.name, lab.function) for lab in cal if len(lab.functions) > 1]),
        (SDG_MODULE_HEADER, list(cal.module_header)),
    ]
    crits = cal.variant_criteria
    if not any(items for _g, items in groups) and not crits:
        return
    o.open("SDGS")
    for gid, items in groups:
        if items:
            o.lines.append(f'{" " * o.depth}<SDG GID="{gid}">')
            o.depth += 1
            for key, text in items:
                _check_chars(key, gid, text)
                _sd(o, key, text)
            o.close("SDG")
    if crits:
        o.lines.append(f'{" " * o.depth}<SDG GID="{SDG_VARIANT_CRITERIA}">')
        o.depth += 1
        for name, values in crits.items():
            o.lines.append(f'{" " * o.depth}<SDG GID="{_esc_attr(name)}">')
            o.depth += 1
            for v in values:
                _sd(o, "VALUE", v)
            o.close("SDG")
        o.close("SDG")
    o.close("SDGS")


def _entry(cal: CalibrationData) -> tuple[str, str, str] | None:
    """The change-history entry, or None when the provenance carries no ``date`` (the writer
    never reads the clock, so the same data always gives the same text; the exporter stamps
    the export time into the provenance)."""
    p = cal.provenance
    if not p.get("date"):
        return None
    return (p.get("state", "prelimcalibrated"), p["date"], p.get("user", "hil-calibrate"))


def dumps(cal: CalibrationData) -> str:
    """Write ``cal`` as CDFX (CDF 2.0) XML text (UTF-8 declared), valid against the CDF 2.0
    XSD and DTD.

    Raises
    ------
    FormatError
        Text that XML 1.0 cannot carry (control characters); the label is named.
    """
    o = _Out()
    o.lines += ['<?xml version="1.0" encoding="UTF-8"?>', DOCTYPE]
    o.open("MSRSW")
    o.leaf("SHORT-NAME", _short_name(cal.provenance.get("campaign", "calibration")))
    o.leaf("CATEGORY", "CDF20")
    o.open("SW-SYSTEMS")
    o.open("SW-SYSTEM")
    o.leaf("SHORT-NAME", "hil-calibrate")
    o.open("SW-INSTANCE-SPEC")
    o.open("SW-INSTANCE-TREE")
    o.leaf("SHORT-NAME", "calibration")
    o.leaf("CATEGORY", "VCD" if any(lab.variant for lab in cal) else "NO_VCD")
    if cal.functions:
        o.open("SW-CS-COLLECTIONS")
        for name, (version, desc) in cal.functions.items():
            _check_chars(name, "function version", version)
            _check_chars(name, "function description", desc)
            o.open("SW-CS-COLLECTION")
            o.leaf("CATEGORY", "FEATURE")
            o.leaf("SW-FEATURE-REF", name)
            if version:
                o.leaf("REVISION", version)
            o.close("SW-CS-COLLECTION")
        o.close("SW-CS-COLLECTIONS")
    entry = _entry(cal)
    for label in cal:
        _instance(o, label, entry)
    for tag in ("SW-INSTANCE-TREE", "SW-INSTANCE-SPEC", "SW-SYSTEM", "SW-SYSTEMS"):
        o.close(tag)
    _sdgs(o, cal)
    o.close("MSRSW")
    return "\n".join(o.lines) + "\n"


def _short_name(text: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_]", "_", text)[:128]
    return s if s and (s[0].isalpha() or s[0] == "_") else f"_{s}"


# ----------------------------------------------------------------------------------- reader
def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1] if tag[:1] == "{" else tag


def _strip_ns(root: ET.Element) -> None:
    for el in root.iter():
        if isinstance(el.tag, str) and el.tag[:1] == "{":
            el.tag = _local(el.tag)


@dataclass
class _Ctx:
    source: str | None
    label_functions: dict[str, str] = field(default_factory=dict)

    def err(self, msg: str, path: str) -> FormatError:
        return FormatError(msg, path=self.source, element=path)


def _children(el: ET.Element, tag: str, path: str) -> list[tuple[ET.Element, str]]:
    kids = el.findall(tag)
    if len(kids) == 1:
        return [(kids[0], f"{path}/{tag}")]
    return [(c, f"{path}/{tag}[{i}]") for i, c in enumerate(kids, start=1)]


def _one(
    ctx: _Ctx, el: ET.Element, tag: str, path: str, *, required: bool = True
) -> tuple[ET.Element | None, str]:
    kids = list(el.iterchildren(tag)) if hasattr(el, "iterchildren") else el.findall(tag)
    if len(kids) > 1:
        raise ctx.err(f"more than one {tag}", f"{path}/{tag}[2]")
    if not kids:
        if required:
            raise ctx.err(f"missing element {tag}", path)
        return None, f"{path}/{tag}"
    return kids[0], f"{path}/{tag}"


def _req(ctx: _Ctx, el: ET.Element, tag: str, path: str) -> tuple[ET.Element, str]:
    child, p = _one(ctx, el, tag, path, required=True)
    if child is None:  # _one raised already; keeps type checkers informed
        raise ctx.err(f"missing element {tag}", path)
    return child, p


def _text(
    ctx: _Ctx, el: ET.Element, tag: str, path: str, *, required: bool = False, strip: bool = False
) -> str:
    child, _ = _one(ctx, el, tag, path, required=required)
    if child is None:
        return ""
    t = child.text or ""
    return t.strip() if strip else t


def _numbers(ctx: _Ctx, el: ET.Element, path: str) -> list[float]:
    texts = [c.text or "" for c in el.iterfind("V")]
    try:
        return parse_floats(texts, path=ctx.source, element=path)
    except FormatError:
        for i, t in enumerate(texts, start=1):
            parse_float(t.strip(), path=ctx.source, element=f"{path}/V[{i}]")
        raise


def _values(ctx: _Ctx, el: ET.Element, path: str) -> list:
    """The V numbers or the VT texts directly under ``el`` (not both)."""
    vts = el.findall("VT")
    if not vts:
        return _numbers(ctx, el, path)
    if el.find("V") is not None:
        raise ctx.err("mixes V and VT values (all numbers or all texts)", path)
    return [c.text or "" for c in vts]


def _grid(ctx: _Ctx, phys: ET.Element, path: str) -> list:
    """Values of ``SW-VALUES-PHYS``: a flat list, or nested lists for (nested) VG."""
    groups = _children(phys, "VG", path)
    if not groups:
        return _values(ctx, phys, path)
    if phys.find("V") is not None or phys.find("VT") is not None:
        raise ctx.err("mixes VG and V/VT", path)
    rows = [_grid(ctx, vg, gp) for vg, gp in groups]
    if len({len(r) for r in rows}) != 1:
        raise ctx.err("VG rows of different lengths", path)
    return rows


_AXIS_CATS = ("STD_AXIS", "FIX_AXIS", "COM_AXIS", "CURVE_AXIS", "RES_AXIS")


def _read_axis(
    ctx: _Ctx, cont: ET.Element, path: str, axes: dict[str, Label], fixed_seen: list[bool]
) -> Axis:
    cat = _text(ctx, cont, "CATEGORY", path, strip=True)
    ref = _text(ctx, cont, "SW-INSTANCE-REF", path, strip=True)
    if not cat:  # "CATEGORY at SW-AXIS-CONT not necessary when referenced"
        cat = "COM_AXIS" if ref else "STD_AXIS"
    unit = _text(ctx, cont, "UNIT-DISPLAY-NAME", path)
    if cat not in _AXIS_CATS:
        raise ctx.err(f"unsupported axis category {cat!r} ({', '.join(_AXIS_CATS)})", path)
    fixed_seen.append(cat == "FIX_AXIS")
    if cat in ("COM_AXIS", "CURVE_AXIS", "RES_AXIS") and not ref:
        raise ctx.err(f"a {cat} needs an SW-INSTANCE-REF", path)
    phys, ppath = _one(ctx, cont, "SW-VALUES-PHYS", path, required=False)
    if phys is not None:
        values = _values(ctx, phys, ppath)
    elif ref in axes and cat in ("COM_AXIS", "CURVE_AXIS"):
        # COM_AXIS: the axis instance's breakpoints; CURVE_AXIS: the values of the curve
        # that computes the breakpoints.
        values = np.asarray(axes[ref].value).tolist()
        unit = unit or axes[ref].unit
    else:
        raise ctx.err(
            f"{cat} reference {ref!r}: no breakpoints here and no "
            f"{cat if cat != 'RES_AXIS' else 'usable'} instance of that name in the file",
            path,
        )
    size = _one(ctx, cont, "SW-ARRAYSIZE", path, required=False)[0]
    if size is not None and [int(v) for v in _numbers(ctx, size, path)] != [len(values)]:
        raise ctx.err(f"SW-ARRAYSIZE does not match the {len(values)} breakpoints", path)
    try:
        # only a COM_AXIS is a shared axis label here; the others are private breakpoints
        return Axis(values, unit, ref if cat == "COM_AXIS" else None)
    except ConfigError as exc:
        raise ctx.err(str(exc), path) from None


def _variant(ctx: _Ctx, var: ET.Element, vpath: str) -> str:
    crits, cpath = _one(ctx, var, "SW-VCD-CRITERION-VALUES", vpath, required=False)
    if crits is None:
        return ""
    pairs = []
    for cv, p in _children(crits, "SW-VCD-CRITERION-VALUE", cpath):
        ref = _text(ctx, cv, "SW-VCD-CRITERION-REF", p, required=True, strip=True)
        pairs.append((ref, _text(ctx, cv, "VT", p, required=True, strip=True)))
    return variant_text(pairs)


def _scalar(ctx: _Ctx, kind: str, cat: str, phys: ET.Element, ppath: str) -> object:
    if kind == "text":
        vts = phys.findall("VT")
        if len(vts) != 1:
            raise ctx.err(f"an ASCII instance needs one VT, found {len(vts)}", ppath)
        return vts[0].text or ""
    if kind == "boolean":
        vals = [c for c in phys if c.tag in ("V", "VT")]
        tok = (vals[0].text or "").strip().lower() if len(vals) == 1 else None
        if tok not in ("0", "1", "true", "false", "0.0", "1.0"):
            raise ctx.err(f"a BOOLEAN needs one V of 0/1 or true/false, got {tok!r}", ppath)
        return tok in ("1", "true", "1.0")
    vals = _values(ctx, phys, ppath)
    if len(vals) != 1:
        raise ctx.err(f"a {cat} needs one V (or VT), found {len(vals)}", ppath)
    return vals[0]


def _map_rows(ctx: _Ctx, name: str, phys: ET.Element, ppath: str, x: Axis, y: Axis) -> list:
    groups = _children(phys, "VG", ppath)
    if len(groups) != len(y):
        raise ctx.err(f"map {name!r}: {len(y)} y breakpoints but {len(groups)} VG", ppath)
    rows = []
    for (vg, gp), yv in zip(groups, y.values.tolist(), strict=True):
        lab = _text(ctx, vg, "LABEL", gp, strip=True)
        if lab and (
            lab != yv
            if isinstance(yv, str)
            else parse_float(lab, path=ctx.source, element=f"{gp}/LABEL") != yv
        ):
            raise ctx.err(
                f"map {name!r}: VG LABEL {lab} does not match the y breakpoint {yv!r}",
                f"{gp}/LABEL",
            )
        row = _values(ctx, vg, gp)
        if len(row) != len(x):
            raise ctx.err(f"map {name!r}: {len(x)} x breakpoints but {len(row)} V in this VG", gp)
        rows.append(row)
    return rows


def _axes_of(
    ctx: _Ctx, kind: str, cat: str, var: ET.Element, vpath: str, axes: dict[str, Label]
) -> tuple[Axis | None, Axis | None, bool]:
    if kind not in ("curve", "map"):
        return None, None, False
    fixed_seen: list[bool] = []
    conts, apath = _req(ctx, var, "SW-AXIS-CONTS", vpath)
    ac = _children(conts, "SW-AXIS-CONT", apath)
    want = 1 if kind == "curve" else 2
    if len(ac) != want:
        raise ctx.err(f"a {cat} needs {want} SW-AXIS-CONT, found {len(ac)}", apath)
    x = _read_axis(ctx, ac[0][0], ac[0][1], axes, fixed_seen)
    y = _read_axis(ctx, ac[1][0], ac[1][1], axes, fixed_seen) if kind == "map" else None
    if any(fixed_seen) and not all(fixed_seen):
        raise ctx.err("mixed FIX_AXIS and other axis categories cannot be represented", apath)
    return x, y, any(fixed_seen)


def _read_instance(ctx: _Ctx, inst: ET.Element, path: str, axes: dict[str, Label]) -> Label:
    name = _text(ctx, inst, "SHORT-NAME", path, required=True, strip=True)
    cat = _text(ctx, inst, "CATEGORY", path, required=True, strip=True)
    if cat not in _KIND:
        raise ctx.err(
            f"instance {name!r}: unsupported category {cat!r} (supported: {', '.join(_KIND)})",
            f"{path}/CATEGORY",
        )
    kind = _KIND[cat]
    function = ctx.label_functions.get(name) or _text(ctx, inst, "SW-FEATURE-REF", path, strip=True)
    variants, vpath = _req(ctx, inst, "SW-INSTANCE-PROPS-VARIANTS", path)
    var, vpath = _req(ctx, variants, "SW-INSTANCE-PROPS-VARIANT", vpath)
    variant = _variant(ctx, var, vpath)
    cont, cont_path = _req(ctx, var, "SW-VALUE-CONT", vpath)
    unit = _text(ctx, cont, "UNIT-DISPLAY-NAME", cont_path)
    phys, ppath = _req(ctx, cont, "SW-VALUES-PHYS", cont_path)
    x, y, fixed = _axes_of(ctx, kind, cat, var, vpath, axes)
    value: object
    if kind in ("text", "boolean", "value"):
        value = _scalar(ctx, kind, cat, phys, ppath)
    elif kind == "map" and x is not None and y is not None:
        value = _map_rows(ctx, name, phys, ppath, x, y)
    else:  # value_block, curve, axis
        value = _grid(ctx, phys, ppath)
        if kind != "value_block" and value and isinstance(value[0], list):
            raise ctx.err(f"a {cat} takes V, not VG", ppath)
        size_el, spath = _one(ctx, cont, "SW-ARRAYSIZE", cont_path, required=False)
        if size_el is not None:
            size = [int(v) for v in _numbers(ctx, size_el, spath)]
            shape = np.shape(value)
            if tuple(reversed(size)) != shape:
                raise ctx.err(
                    f"SW-ARRAYSIZE {size} does not match the {shape[::-1]} values found", spath
                )
    try:
        return Label(
            name,
            kind,
            value,  # type: ignore[arg-type]
            x=x,
            y=y,
            unit=unit,
            long_name=_text(ctx, inst, "LONG-NAME", path),
            function=function,
            display_name=_text(ctx, inst, "DISPLAY-NAME", path),
            fixed=fixed,
            variant=variant,
        )
    except ConfigError as exc:
        raise ctx.err(str(exc), path) from None


def _parse_error_path(data: str | bytes) -> str:
    """Element path open at the point an XML parse fails (for truncated files).

    Parsed again with the same hardened parser, so nothing is expanded here either.
    """
    parser = ET.XMLPullParser(
        events=("start", "end"), _parser=DefusedXMLParser(forbid_dtd=False, forbid_entities=True)
    )
    stack: list[list] = [["", {}]]  # [path, sibling counts]
    try:
        parser.feed(data)
        parser.close()
    except (ET.ParseError, DefusedXmlException):
        pass
    try:
        for event, el in parser.read_events():
            tag = _local(el.tag)
            if event == "start":
                counts = stack[-1][1]
                counts[tag] = counts.get(tag, 0) + 1
                stack.append([f"{stack[-1][0]}/{tag}[{counts[tag]}]", {}])
            else:
                stack.pop()
    except (ET.ParseError, DefusedXmlException):
        pass  # the events before the error are what we want
    return stack[-1][0] or "/"


def loads(
    text: str | bytes, source: str | None = None, *, skip_unsupported: bool = False
) -> CalibrationData:
    """Read CDFX (CDF 2.0) XML (text, or bytes with the encoding declared in the file).

    Parsing is hardened (lxml with entity resolution, DTD loading and network access off; the
    element path of a syntax error is found with :mod:`defusedxml`'s parser): a document that
    declares entities (entity expansion, "billion laughs", external entities) is refused
    without expanding or fetching anything.

    Parameters
    ----------
    skip_unsupported : bool
        Read every instance that can be read; list the others (name, element path, reason)
        in the result's ``skipped`` (each logged). Without it they refuse the file with
        :class:`~plant.ecu.formats._common.UnsupportedContentError` listing them all.

    Raises
    ------
    FormatError
        Not well-formed or truncated XML (with the line, column and the element path open
        there), entity declarations, not an MSRSW document, a missing structural element.
    UnsupportedContentError
        Instances that cannot be read: unsupported category, a bad number, values not
        matching the axes (each with its element path).
    """
    with gc_paused():
        return _loads(text, source, skip_unsupported)


def _refuse_entities(source: str | None, raw: str, detail: str) -> FormatError:
    pos = raw.find("<!ENTITY")
    line = raw.count("\n", 0, pos) + 1 if pos >= 0 else None
    return FormatError(
        f"refused: the document declares entities ({detail}); entity expansion and external "
        "entities are not allowed in calibration data",
        path=source,
        line=line,
        element="/!DOCTYPE",
    )


def _parse(text: str | bytes, source: str | None) -> ET.Element:
    """Parse with lxml, hardened: no entity is resolved or loaded, no DTD, no network; a
    document that declares entities is refused (checked before anything is read from it)."""
    from lxml import etree

    opts = {
        "resolve_entities": False,
        "no_network": True,
        "load_dtd": False,
        "huge_tree": False,
        "remove_comments": True,
        "remove_pis": True,
    }
    data = text.encode("utf-8") if isinstance(text, str) else text
    parser = etree.XMLParser(encoding="utf-8" if isinstance(text, str) else None, **opts)
    raw = text if isinstance(text, str) else text[:65536].decode("utf-8", "replace")
    try:
        root = etree.fromstring(data, parser)
    except etree.XMLSyntaxError as exc:
        if "<!ENTITY" in raw:  # never let the element-path pass below see entities
            raise _refuse_entities(source, raw, "<!ENTITY ...>") from None
        where = _parse_error_path(text)
        line = exc.lineno if exc.lineno else None
        col = exc.position[1] if exc.position else None
        raise FormatError(
            f"not well-formed XML ({exc.msg}; line {line}, column {col}); open element {where}",
            path=source,
            line=line,
            element=where,
        ) from None
    dtd = root.getroottree().docinfo.internalDTD
    if dtd is not None and any(True for _ in dtd.iterentities()):
        names = ", ".join(e.name for e in dtd.iterentities())
        raise _refuse_entities(source, raw, f"<!ENTITY {names}>")
    return root


def _loads(text: str | bytes, source: str | None, skip: bool) -> CalibrationData:
    ctx = _Ctx(source)
    root = _parse(text, source)
    if root.tag[:1] == "{":
        _strip_ns(root)
    if root.tag != "MSRSW":
        raise ctx.err(f"root element is {root.tag!r}, not MSRSW", f"/{root.tag}")
    cat = _text(ctx, root, "CATEGORY", "/MSRSW", strip=True)
    if cat != "CDF20":
        log.warning("%s: MSRSW CATEGORY is %r, not CDF20; reading it anyway", source or "CDFX", cat)
    cal = CalibrationData()
    descriptions = _read_sdgs(ctx, cal, root)
    systems, spath = _req(ctx, root, "SW-SYSTEMS", "/MSRSW")
    instances: list[tuple[ET.Element, str]] = []
    for system, sp in _children(systems, "SW-SYSTEM", spath):
        spec, specp = _req(ctx, system, "SW-INSTANCE-SPEC", sp)
        for tree, tp in _children(spec, "SW-INSTANCE-TREE", specp):
            _read_tree_meta(ctx, cal, tree, tp, descriptions)
            instances.extend(_children(tree, "SW-INSTANCE", tp))
    skipped: list[Skipped] = []
    axes: dict[str, Label] = {}
    for inst, ip in instances:  # shared axes and curve axes first: others refer to them
        if (inst.findtext("CATEGORY") or "").strip() in ("COM_AXIS", "CURVE_AXIS"):
            try:
                label = _read_instance(ctx, inst, ip, axes)
            except FormatError:
                continue  # reported in the second pass
            axes[label.name] = label
    for inst, ip in instances:
        name = (inst.findtext("SHORT-NAME") or "").strip() or "?"
        try:
            label = axes.get(name) or _read_instance(ctx, inst, ip, axes)
            try:
                cal.add(label)
            except ConfigError as exc:
                raise ctx.err(str(exc), ip) from None
        except FormatError as exc:
            reason = bare_message(exc)
            skipped.append(Skipped(name, None, reason, element=exc.element or ip))
    if skipped and not skip:
        raise UnsupportedContentError(skipped, path=source)
    for s in skipped:
        log.warning(
            "%s: skipped instance %r at %s: %s", source or "CDFX", s.name, s.element, s.reason
        )
    cal.skipped = skipped
    return cal


def _read_sdgs(ctx: _Ctx, cal: CalibrationData, root: ET.Element) -> dict[str, str]:
    """Provenance, module header, variant coding, function descriptions and label functions
    from the special data groups; returns the function descriptions."""
    descriptions: dict[str, str] = {}
    sdgs, sp = _one(ctx, root, "SDGS", "/MSRSW", required=False)
    if sdgs is None:
        return descriptions
    for sdg, gp in _children(sdgs, "SDG", sp):
        gid = sdg.get("GID", "")
        pairs = [(sd.get("GID", ""), sd.text or "") for sd in sdg.findall("SD")]
        try:
            if gid == SDG_PROVENANCE:
                for k, v in pairs:
                    cal.set_provenance(k, v)
            elif gid == SDG_MODULE_HEADER:
                for k, v in pairs:
                    cal.add_module_header(k, v)
            elif gid == SDG_FUNCTIONS:
                descriptions.update(pairs)
            elif gid == SDG_LABEL_FUNCTIONS:
                ctx.label_functions.update(pairs)
            elif gid == SDG_VARIANT_CRITERIA:
                for crit in sdg.findall("SDG"):
                    cal.add_variant_criterion(
                        crit.get("GID", ""), [sd.text or "" for sd in crit.findall("SD")]
                    )
        except ConfigError as exc:
            raise ctx.err(str(exc), f"{gp}[@GID='{gid}']") from None
    return descriptions


def _read_tree_meta(
    ctx: _Ctx, cal: CalibrationData, tree: ET.Element, tp: str, descriptions: dict[str, str]
) -> None:
    colls, cp = _one(ctx, tree, "SW-CS-COLLECTIONS", tp, required=False)
    if colls is not None:
        for coll, p in _children(colls, "SW-CS-COLLECTION", cp):
            if _text(ctx, coll, "CATEGORY", p, strip=True) != "FEATURE":
                continue
            name = _text(ctx, coll, "SW-FEATURE-REF", p, required=True, strip=True)
            version = _text(ctx, coll, "REVISION", p) or _text(
                ctx, coll, "REVISION-LABEL", p
            )  # REVISION-LABEL / DESC: files of this tool before it followed the schema
            desc = descriptions.get(name) or _text(ctx, coll, "DESC", p)
            try:
                cal.add_function(name, version, desc)
            except ConfigError as exc:
                raise ctx.err(str(exc), p) from None
    hist, hp = _one(ctx, tree, "SW-CS-HISTORY", tp, required=False)
    if hist is not None:  # legacy placement (this tool's files before the schema fix)
        for entry, ep in _children(hist, "CS-ENTRY", hp):
            for sd, sp in _children(entry, "SD", ep):
                gid = sd.get("GID")
                if not gid:
                    raise ctx.err("SD without a GID attribute", sp)
                try:
                    cal.set_provenance(gid, sd.text or "")
                except ConfigError as exc:
                    raise ctx.err(str(exc), sp) from None
