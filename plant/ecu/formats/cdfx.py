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
from dataclasses import dataclass

import numpy as np

from plant.ecu.caldata import Axis, CalibrationData, Label
from plant.ecu.formats._common import gc_paused, parse_float, parse_floats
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
_KIND = {v: k for k, v in _CATEGORY.items()}
_BAD_XML_CHARS = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\ud800-\udfff\ufffe\uffff]")
_CRIT_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\[\]]*=\S+$")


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

    __slots__ = ("depth", "lines")

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.depth = 0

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

    def values(self, tag: str, values: list[float], head: str = "") -> None:
        """``<tag>head<V>v</V>...</tag>`` on one line (numbers with ``repr``)."""
        vs = "".join([f"<V>{v!r}</V>" for v in values])
        self.lines.append(f"{' ' * self.depth}<{tag}>{head}{vs}</{tag}>")


def _check_chars(label: str, what: str, text: str) -> None:
    m = _BAD_XML_CHARS.search(text)
    if m:
        raise FormatError(
            f"CDFX (XML 1.0) cannot carry the character {m.group(0)!r} in the {what} of {label!r}"
        )


def _criteria(label: Label) -> list[tuple[str, str]]:
    toks = label.variant.split(" ")
    if not all(_CRIT_RE.match(t) for t in toks):
        raise FormatError(
            f"CDFX cannot carry the variant {label.variant!r} of label "
            f"{label.name!r}: it must be 'Crit=Value' pairs separated by one blank"
        )
    return [tuple(t.split("=", 1)) for t in toks]  # type: ignore[misc]


def _axis_cont(o: _Out, ax: Axis, fixed: bool) -> None:
    o.open("SW-AXIS-CONT")
    o.leaf("CATEGORY", "COM_AXIS" if ax.name else ("FIX_AXIS" if fixed else "STD_AXIS"))
    if ax.unit:
        o.leaf("UNIT-DISPLAY-NAME", ax.unit)
    if ax.name:
        o.leaf("SW-INSTANCE-REF", ax.name)
    o.values("SW-VALUES-PHYS", ax.values.tolist())
    o.close("SW-AXIS-CONT")


def _instance(o: _Out, label: Label) -> None:
    n = label.name
    for what in ("long_name", "display_name", "unit"):
        _check_chars(n, what, getattr(label, what))
    if label.x is not None:
        _check_chars(n, "x unit", label.x.unit)
    if label.y is not None:
        _check_chars(n, "y unit", label.y.unit)
    k, v = label.kind, label.value
    if k == "text":
        _check_chars(n, "text value", str(v))
    o.open("SW-INSTANCE")
    o.leaf("SHORT-NAME", n)
    if label.long_name:
        o.leaf("LONG-NAME", label.long_name)
    if label.display_name:
        o.leaf("DISPLAY-NAME", label.display_name)
    o.leaf("CATEGORY", _CATEGORY[k])
    if label.function:
        o.leaf("SW-FEATURE-REF", label.function)
    o.open("SW-INSTANCE-PROPS-VARIANTS")
    o.open("SW-INSTANCE-PROPS-VARIANT")
    if label.variant:
        o.open("SW-VCD-CRITERION-VALUES")
        for crit, val in _criteria(label):
            o.open("SW-VCD-CRITERION-VALUE")
            o.leaf("SW-VCD-CRITERION-REF", crit)
            o.leaf("VT", val)
            o.close("SW-VCD-CRITERION-VALUE")
        o.close("SW-VCD-CRITERION-VALUES")
    o.open("SW-VALUE-CONT")
    if label.unit:
        o.leaf("UNIT-DISPLAY-NAME", label.unit)
    if k in ("value_block", "axis"):
        sizes = "".join(f"<V>{s}</V>" for s in reversed(np.shape(v)))
        o.lines.append(f"{' ' * o.depth}<SW-ARRAYSIZE>{sizes}</SW-ARRAYSIZE>")
    if k == "value":
        o.values("SW-VALUES-PHYS", [v])  # type: ignore[list-item]
    elif k == "text":
        o.lines.append(f"{' ' * o.depth}<SW-VALUES-PHYS><VT>{_esc(str(v))}</VT></SW-VALUES-PHYS>")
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
                    o.values("VG", row, f"<LABEL>{yv!r}</LABEL>")
            else:
                for row in arr.tolist():
                    o.values("VG", row)
            o.close("SW-VALUES-PHYS")
    o.close("SW-VALUE-CONT")
    if label.x is not None:
        o.open("SW-AXIS-CONTS")
        _axis_cont(o, label.x, label.fixed)
        if label.y is not None:
            _axis_cont(o, label.y, label.fixed)
        o.close("SW-AXIS-CONTS")
    o.close("SW-INSTANCE-PROPS-VARIANT")
    o.close("SW-INSTANCE-PROPS-VARIANTS")
    o.close("SW-INSTANCE")


def dumps(cal: CalibrationData) -> str:
    """Write ``cal`` as CDFX (CDF 2.0) XML text (UTF-8 declared).

    Raises
    ------
    FormatError
        Text that XML 1.0 cannot carry (control characters), or a variant that is not
        ``Crit=Value`` pairs; the label is named.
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
                o.leaf("REVISION-LABEL", version)
            if desc:
                o.leaf("DESC", desc)
            o.close("SW-CS-COLLECTION")
        o.close("SW-CS-COLLECTIONS")
    if cal.provenance:
        o.open("SW-CS-HISTORY")
        o.open("CS-ENTRY")
        o.leaf("STATE", "prelimcalibrated")
        o.leaf("CSTO", "hil-calibrate")
        for key, val in cal.provenance.items():
            _check_chars(key, "provenance", val)
            o.leaf("SD", val, f' GID="{_esc_attr(key)}"')
        o.close("CS-ENTRY")
        o.close("SW-CS-HISTORY")
    for label in cal:
        _instance(o, label)
    for tag in ("SW-INSTANCE-TREE", "SW-INSTANCE-SPEC", "SW-SYSTEM", "SW-SYSTEMS", "MSRSW"):
        o.close(tag)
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
    kids = el.findall(tag)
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


def _read_axis(
    ctx: _Ctx, cont: ET.Element, path: str, axes: dict[str, Label], fixed_seen: list[bool]
) -> Axis:
    cat = _text(ctx, cont, "CATEGORY", path, required=True, strip=True)
    unit = _text(ctx, cont, "UNIT-DISPLAY-NAME", path)
    if cat not in ("STD_AXIS", "FIX_AXIS", "COM_AXIS"):
        raise ctx.err(
            f"unsupported axis category {cat!r} (STD_AXIS, FIX_AXIS, COM_AXIS)", f"{path}/CATEGORY"
        )
    fixed_seen.append(cat == "FIX_AXIS")
    ref = _text(ctx, cont, "SW-INSTANCE-REF", path, strip=True) if cat == "COM_AXIS" else ""
    if cat == "COM_AXIS" and not ref:
        raise ctx.err("a COM_AXIS needs an SW-INSTANCE-REF", path)
    phys, ppath = _one(ctx, cont, "SW-VALUES-PHYS", path, required=not ref)
    if phys is not None:
        values = _numbers(ctx, phys, ppath)
    elif ref in axes:
        values = np.asarray(axes[ref].value).tolist()
        if not unit:
            unit = axes[ref].unit
    else:
        raise ctx.err(
            f"COM_AXIS reference {ref!r}: no breakpoints here and no COM_AXIS "
            "instance of that name in the file",
            path,
        )
    try:
        return Axis(np.array(values, dtype=float), unit, ref or None)
    except ConfigError as exc:
        raise ctx.err(str(exc), path) from None


def _read_instance(ctx: _Ctx, inst: ET.Element, path: str, axes: dict[str, Label]) -> Label:
    name = _text(ctx, inst, "SHORT-NAME", path, required=True, strip=True)
    cat = _text(ctx, inst, "CATEGORY", path, required=True, strip=True)
    if cat not in _KIND:
        raise ctx.err(
            f"instance {name!r}: unsupported category {cat!r} (supported: {', '.join(_KIND)})",
            f"{path}/CATEGORY",
        )
    kind = _KIND[cat]
    long_name = _text(ctx, inst, "LONG-NAME", path)
    display = _text(ctx, inst, "DISPLAY-NAME", path)
    function = _text(ctx, inst, "SW-FEATURE-REF", path, strip=True)
    variants, vpath = _req(ctx, inst, "SW-INSTANCE-PROPS-VARIANTS", path)
    var, vpath = _req(ctx, variants, "SW-INSTANCE-PROPS-VARIANT", vpath)
    variant = ""
    crits, cpath = _one(ctx, var, "SW-VCD-CRITERION-VALUES", vpath, required=False)
    if crits is not None:
        pairs = []
        for cv, p in _children(crits, "SW-VCD-CRITERION-VALUE", cpath):
            ref = _text(ctx, cv, "SW-VCD-CRITERION-REF", p, required=True, strip=True)
            pairs.append(f"{ref}={_text(ctx, cv, 'VT', p, required=True, strip=True)}")
        variant = " ".join(pairs)
    cont, cont_path = _req(ctx, var, "SW-VALUE-CONT", vpath)
    unit = _text(ctx, cont, "UNIT-DISPLAY-NAME", cont_path)
    phys, ppath = _req(ctx, cont, "SW-VALUES-PHYS", cont_path)
    x = y = None
    fixed_seen: list[bool] = []
    if kind in ("curve", "map"):
        conts, apath = _req(ctx, var, "SW-AXIS-CONTS", vpath)
        ac = _children(conts, "SW-AXIS-CONT", apath)
        want = 1 if kind == "curve" else 2
        if len(ac) != want:
            raise ctx.err(f"a {cat} needs {want} SW-AXIS-CONT, found {len(ac)}", apath)
        x = _read_axis(ctx, ac[0][0], ac[0][1], axes, fixed_seen)
        if kind == "map":
            y = _read_axis(ctx, ac[1][0], ac[1][1], axes, fixed_seen)
        if any(fixed_seen) and not all(fixed_seen):
            raise ctx.err("mixed FIX_AXIS and other axis categories cannot be represented", apath)
    value: object
    if kind == "text":
        vts = [c for c in phys if c.tag == "VT"]
        if len(vts) != 1:
            raise ctx.err(f"an ASCII instance needs one VT, found {len(vts)}", ppath)
        value = vts[0].text or ""
    elif kind == "boolean":
        vals = [c for c in phys if c.tag in ("V", "VT")]
        tok = (vals[0].text or "").strip().lower() if len(vals) == 1 else None
        if tok not in ("0", "1", "true", "false", "0.0", "1.0"):
            raise ctx.err(f"a BOOLEAN needs one V of 0/1 or true/false, got {tok!r}", ppath)
        value = tok in ("1", "true", "1.0")
    elif kind == "value":
        nums = _numbers(ctx, phys, ppath)
        if len(nums) != 1:
            raise ctx.err(f"a VALUE needs one V, found {len(nums)}", ppath)
        value = nums[0]
    elif kind == "map" and x is not None and y is not None:
        groups = _children(phys, "VG", ppath)
        if len(groups) != len(y):
            raise ctx.err(f"map {name!r}: {len(y)} y breakpoints but {len(groups)} VG", ppath)
        rows = []
        for (vg, gp), yv in zip(groups, y.values.tolist(), strict=True):
            lab = _text(ctx, vg, "LABEL", gp, strip=True)
            if lab and parse_float(lab, path=ctx.source, element=f"{gp}/LABEL") != yv:
                raise ctx.err(
                    f"map {name!r}: VG LABEL {lab} does not match the y breakpoint {yv!r}",
                    f"{gp}/LABEL",
                )
            row = _numbers(ctx, vg, gp)
            if len(row) != len(x):
                raise ctx.err(
                    f"map {name!r}: {len(x)} x breakpoints but {len(row)} V in this VG", gp
                )
            rows.append(row)
        value = np.array(rows, dtype=float)
    else:  # value_block, curve, axis
        groups = _children(phys, "VG", ppath)
        if groups:
            if kind != "value_block":
                raise ctx.err(f"a {cat} takes V, not VG", ppath)
            rows = [_numbers(ctx, vg, gp) for vg, gp in groups]
            if len({len(r) for r in rows}) != 1:
                raise ctx.err("VG rows of different lengths", ppath)
            value = np.array(rows, dtype=float)
        else:
            value = np.array(_numbers(ctx, phys, ppath), dtype=float)
        size_el, spath = _one(ctx, cont, "SW-ARRAYSIZE", cont_path, required=False)
        if size_el is not None:
            size = [int(v) for v in _numbers(ctx, size_el, spath)]
            arr = np.asarray(value)
            if tuple(reversed(size)) != arr.shape:
                raise ctx.err(
                    f"SW-ARRAYSIZE {size} does not match the {arr.shape[::-1]} values found", spath
                )
    try:
        return Label(
            name,
            kind,
            value,
            x=x,
            y=y,
            unit=unit,
            long_name=long_name,  # type: ignore[arg-type]
            function=function,
            display_name=display,
            fixed=any(fixed_seen),
            variant=variant,
        )
    except ConfigError as exc:
        raise ctx.err(str(exc), path) from None


def _parse_error_path(data: str | bytes) -> str:
    """Element path open at the point an XML parse fails (for truncated files)."""
    parser = ET.XMLPullParser(events=("start", "end"))
    stack: list[list] = [["", {}]]  # [path, sibling counts]
    try:
        parser.feed(data)
        parser.close()
    except ET.ParseError:
        pass
    for event, el in parser.read_events():
        tag = _local(el.tag)
        if event == "start":
            counts = stack[-1][1]
            counts[tag] = counts.get(tag, 0) + 1
            stack.append([f"{stack[-1][0]}/{tag}[{counts[tag]}]", {}])
        else:
            stack.pop()
    return stack[-1][0] or "/"


def loads(text: str | bytes, source: str | None = None) -> CalibrationData:
    """Read CDFX (CDF 2.0) XML (text, or bytes with the encoding declared in the file).

    Raises
    ------
    FormatError
        Not well-formed or truncated XML (with the line and the element path open there),
        not an MSRSW document, a missing element, a bad number, an unsupported category,
        values not matching the axes; always with the element path.
    """
    with gc_paused():
        return _loads(text, source)


def _loads(text: str | bytes, source: str | None) -> CalibrationData:
    ctx = _Ctx(source)
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        line = exc.position[0] if exc.position else None
        where = _parse_error_path(text)
        raise FormatError(
            f"not well-formed XML ({exc}); open element {where}",
            path=source,
            line=line,
            element=where,
        ) from None
    if root.tag[:1] == "{":
        _strip_ns(root)
    if root.tag != "MSRSW":
        raise ctx.err(f"root element is {root.tag!r}, not MSRSW", f"/{root.tag}")
    cat = _text(ctx, root, "CATEGORY", "/MSRSW", strip=True)
    if cat != "CDF20":
        log.warning("%s: MSRSW CATEGORY is %r, not CDF20; reading it anyway", source or "CDFX", cat)
    cal = CalibrationData()
    systems, spath = _req(ctx, root, "SW-SYSTEMS", "/MSRSW")
    instances: list[tuple[ET.Element, str]] = []
    for system, sp in _children(systems, "SW-SYSTEM", spath):
        spec, specp = _req(ctx, system, "SW-INSTANCE-SPEC", sp)
        for tree, tp in _children(spec, "SW-INSTANCE-TREE", specp):
            _read_tree_meta(ctx, cal, tree, tp)
            instances.extend(_children(tree, "SW-INSTANCE", tp))
    axes: dict[str, Label] = {}
    for inst, ip in instances:
        if (inst.findtext("CATEGORY") or "").strip() == "COM_AXIS":
            label = _read_instance(ctx, inst, ip, axes)
            axes[label.name] = label
    for inst, ip in instances:
        name = (inst.findtext("SHORT-NAME") or "").strip()
        if (inst.findtext("CATEGORY") or "").strip() == "COM_AXIS" and name in axes:
            label = axes[name]
        else:
            label = _read_instance(ctx, inst, ip, axes)
        try:
            cal.add(label)
        except ConfigError as exc:
            raise ctx.err(str(exc), ip) from None
    return cal


def _read_tree_meta(ctx: _Ctx, cal: CalibrationData, tree: ET.Element, tp: str) -> None:
    colls, cp = _one(ctx, tree, "SW-CS-COLLECTIONS", tp, required=False)
    if colls is not None:
        for coll, p in _children(colls, "SW-CS-COLLECTION", cp):
            if _text(ctx, coll, "CATEGORY", p, strip=True) != "FEATURE":
                continue
            name = _text(ctx, coll, "SW-FEATURE-REF", p, required=True, strip=True)
            try:
                cal.add_function(
                    name, _text(ctx, coll, "REVISION-LABEL", p), _text(ctx, coll, "DESC", p)
                )
            except ConfigError as exc:
                raise ctx.err(str(exc), p) from None
    hist, hp = _one(ctx, tree, "SW-CS-HISTORY", tp, required=False)
    if hist is not None:
        for entry, ep in _children(hist, "CS-ENTRY", hp):
            for sd, sp in _children(entry, "SD", ep):
                gid = sd.get("GID")
                if not gid:
                    raise ctx.err("SD without a GID attribute", sp)
                try:
                    cal.set_provenance(gid, sd.text or "")
                except ConfigError as exc:
                    raise ctx.err(str(exc), sp) from None
