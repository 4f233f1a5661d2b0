"""DCM (DAMOS "Konservierung", ``KONSERVIERUNG_FORMAT 2.0``) reader and writer.

Blocks written and read:

============================  ==============================================================
label kind                    DCM block
============================  ==============================================================
value                         ``FESTWERT name`` with ``WERT v``, or ``TEXT "verbal value"``
text                          ``TEXTSTRING name`` with ``TEXT "string"`` (ASCII string)
value_block                   ``FESTWERTEBLOCK name nx [@ ny]`` with ``WERT`` or ``TEXT`` rows
curve                         ``KENNLINIE`` / ``FESTKENNLINIE`` (fixed) / ``GRUPPENKENNLINIE``
                              (shared axis) ``name nx`` with ``ST/X`` (or text ``ST_TX/X``)
                              and ``WERT`` (or ``TEXT``)
map                           ``KENNFELD`` / ``FESTKENNFELD`` / ``GRUPPENKENNFELD``
                              ``name nx ny`` with ``ST/X``, then ``ST/Y y`` + ``WERT`` row per y
                              (``ST_TX/X``, ``ST_TX/Y`` and ``TEXT`` rows for text)
axis                          ``STUETZSTELLENVERTEILUNG name nx`` with ``ST/X`` (or ``ST_TX/X``)
boolean                       not representable: writing one raises :class:`FormatError`
============================  ==============================================================

File level: ``MODULKOPF key "text"`` lines (kept in order), the ``FUNKTIONEN`` block (``FKT
name "version" "description"``) and the ``VARIANTENKODIERUNG`` block (``KRITERIUM name value
...``). Label attributes ``LANGNAME``, ``DISPLAYNAME``, ``FUNKTION`` (one or several names; the
line may repeat), ``VAR`` (``Crit=Value`` criteria, values bare or quoted, separated by blanks
or commas; the line may repeat), ``EINHEIT_X/Y/W``. Comment lines start with ``*``, ``!`` or
``.``, anywhere. Two comment forms carry data (other tools ignore them): ``*SSTX name`` /
``*SSTY name`` inside a ``GRUPPEN*`` block name its shared axes (as INCA writes them), and
``* @provenance key "value"`` lines in the header carry the provenance.

Axes are kept as they are: increasing, or decreasing (ASAP2 ``MONOTONY STRICT_DECREASE``; the
plant's ECU refuses those where it needs increasing ones, saying so), or text.

Rows of ``ST/X`` and ``WERT`` are written 6 values a line (each line repeating its keyword);
the reader also accepts continuation lines of bare numbers or quoted texts. Numbers are
written with ``repr`` so a round trip is exact. Quoted strings use backslash escapes for
``\\ " \\n \\r \\t``.

Errors are :class:`~plant.errors.FormatError` with the 1-based line number. A label the reader
cannot represent (bad counts, mixed text and numbers, an unknown block keyword, a duplicate)
does not stop the reading: every such label is collected with its line and reason, and the
file is then refused with the whole list (:class:`UnsupportedContentError`), or, with
``skip_unsupported=True``, read without them and the list kept in
:attr:`CalibrationData.skipped` (each also logged as a warning). Structural faults (a missing
``END``, an unterminated string, a bad ``FUNKTIONEN`` entry) always refuse the file, and so
does a file without content.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from plant.ecu.caldata import Axis, CalibrationData, Label, variant_text
from plant.ecu.formats._common import (
    Quoted,
    Skipped,
    UnsupportedContentError,
    bare_message,
    fmt_float,
    gc_paused,
    parse_floats,
    quote,
    tokenize,
)
from plant.errors import ConfigError, FormatError

log = logging.getLogger(__name__)

NAME = "dcm"
SUFFIXES = (".dcm",)
#: Label kinds this format carries.
KINDS = ("value", "text", "value_block", "curve", "map", "axis")

PER_LINE = 6
_IND = "   "

_CURVES = {"KENNLINIE": None, "FESTKENNLINIE": "fixed", "GRUPPENKENNLINIE": "group"}
_MAPS = {"KENNFELD": None, "FESTKENNFELD": "fixed", "GRUPPENKENNFELD": "group"}
_BLOCKS = (
    "FESTWERT",
    "TEXTSTRING",
    "FESTWERTEBLOCK",
    "STUETZSTELLENVERTEILUNG",
    *_CURVES,
    *_MAPS,
)
_FILE_BLOCKS = ("FUNKTIONEN", "VARIANTENKODIERUNG")
_ATTRS = ("LANGNAME", "DISPLAYNAME", "FUNKTION", "VAR", "EINHEIT_X", "EINHEIT_Y", "EINHEIT_W")
_VALUES = ("WERT", "TEXT", "ST/X", "ST_TX/X", "ST/Y", "ST_TX/Y")
_XS = {"ST/X", "ST_TX/X", "EINHEIT_X"}
_ALLOWED = {
    "FESTWERT": {"WERT", "TEXT", "EINHEIT_W"},
    "TEXTSTRING": {"TEXT", "EINHEIT_W"},
    "FESTWERTEBLOCK": {"WERT", "TEXT", "EINHEIT_W"},
    "STUETZSTELLENVERTEILUNG": _XS,
    **{k: {"WERT", "TEXT", "EINHEIT_W", *_XS} for k in _CURVES},
    **{k: {"WERT", "TEXT", "EINHEIT_W", "ST/Y", "ST_TX/Y", "EINHEIT_Y", *_XS} for k in _MAPS},
}
_COMMON = {"LANGNAME", "DISPLAYNAME", "FUNKTION", "VAR"}
_REPEATABLE = {"FUNKTION", "VAR"}
_VAR_RE = re.compile(r'\s*([A-Za-z_][A-Za-z0-9_.\[\]]*)\s*=\s*(?:"([^"]*)"\s*,?|([^\s"]+))\s*')


# ----------------------------------------------------------------------------------- writer
def _rows(keyword: str, values: list) -> list[str]:
    """``WERT``/``ST/X`` rows of numbers, or ``TEXT``/``ST_TX/X`` rows of quoted texts."""
    fmt = quote if values and isinstance(values[0], str) else repr
    out = []
    for i in range(0, len(values), PER_LINE):
        out.append(f"{_IND}{keyword} " + " ".join(map(fmt, values[i : i + PER_LINE])))
    return out


def _kw(numeric: str, text: str, arr: np.ndarray) -> str:
    return text if arr.dtype.kind == "U" else numeric


def _attrs(label: Label) -> list[str]:
    out = []
    if label.long_name:
        out.append(f"{_IND}LANGNAME {quote(label.long_name)}")
    if label.display_name:
        out.append(f"{_IND}DISPLAYNAME {quote(label.display_name)}")
    if label.function:
        out.append(f"{_IND}FUNKTION {label.function}")
    if label.variant:
        out.append(f"{_IND}VAR {label.variant}")
    return out


def _check_writable(label: Label) -> None:
    n = label.name
    if label.kind == "boolean":
        raise FormatError(
            f"DCM cannot carry label {n!r} of kind 'boolean' (DCM has no "
            "boolean type); write it as cdfx, csv or json, or make it a value"
        )
    if label.kind == "value_block" and np.ndim(label.value) > 2:
        raise FormatError(
            f"DCM cannot carry the {np.ndim(label.value)}-D value block {n!r} "
            "(FESTWERTEBLOCK has at most 2 dimensions); write it as cdfx or json"
        )


def _curve_or_map(label: Label) -> list[str]:
    n, k, x, y = label.name, label.kind, label.x, label.y
    if x is None or (k == "map" and y is None):  # cannot happen for a valid Label
        raise FormatError(f"label {n!r}: {k} without its axes")
    shared = [a for a in (x, y) if a is not None and a.name]
    prefix = "GRUPPEN" if shared else ("FEST" if label.fixed else "")
    arr = np.asarray(label.value)
    wkw = _kw("WERT", "TEXT", arr)
    head = f"{prefix}KENNLINIE {n} {len(x)}" if k == "curve" else f"{prefix}KENNFELD {n} {len(x)}"
    lines = [head + ("" if y is None else f" {len(y)}"), *_attrs(label)]
    lines.append(f"{_IND}EINHEIT_X {quote(x.unit)}")
    if y is not None:
        lines.append(f"{_IND}EINHEIT_Y {quote(y.unit)}")
    lines.append(f"{_IND}EINHEIT_W {quote(label.unit)}")
    if x.name:
        lines.append(f"*SSTX {x.name}")
    if y is not None and y.name:
        lines.append(f"*SSTY {y.name}")
    lines.extend(_rows(_kw("ST/X", "ST_TX/X", x.values), x.values.tolist()))
    if y is None:
        lines.extend(_rows(wkw, arr.tolist()))
        return lines
    ykw = _kw("ST/Y", "ST_TX/Y", y.values)
    fmt = quote if y.is_text else repr
    for yv, row in zip(y.values.tolist(), arr.tolist(), strict=True):
        lines.append(f"{_IND}{ykw} {fmt(yv)}")
        lines.extend(_rows(wkw, row))
    return lines


def _block(label: Label) -> list[str]:
    _check_writable(label)
    k, n = label.kind, label.name
    unit = f"{_IND}EINHEIT_W {quote(label.unit)}"
    if k == "value":
        lines = [f"FESTWERT {n}", *_attrs(label), unit]
        if isinstance(label.value, str):
            lines.append(f"{_IND}TEXT {quote(label.value)}")
        else:
            lines.append(f"{_IND}WERT {fmt_float(label.value)}")  # type: ignore[arg-type]
    elif k == "text":
        lines = [f"TEXTSTRING {n}", *_attrs(label)]
        if label.unit:
            lines.append(unit)
        lines.append(f"{_IND}TEXT {quote(label.value)}")  # type: ignore[arg-type]
    elif k == "value_block":
        arr = np.asarray(label.value)
        head = (
            f"FESTWERTEBLOCK {n} {arr.shape[0]}"
            if arr.ndim == 1
            else f"FESTWERTEBLOCK {n} {arr.shape[1]} @ {arr.shape[0]}"
        )
        lines = [head, *_attrs(label), unit]
        for row in np.atleast_2d(arr).tolist():
            lines.extend(_rows(_kw("WERT", "TEXT", arr), row))
    elif k == "axis":
        arr = np.asarray(label.value)
        lines = [
            f"STUETZSTELLENVERTEILUNG {n} {arr.size}",
            *_attrs(label),
            f"{_IND}EINHEIT_X {quote(label.unit)}",
            *_rows(_kw("ST/X", "ST_TX/X", arr), arr.tolist()),
        ]
    else:
        lines = _curve_or_map(label)
    lines.append("END")
    return lines


def dumps(cal: CalibrationData) -> str:
    """Write ``cal`` as DCM 2.0 text.

    Raises
    ------
    FormatError
        A label DCM cannot carry (a boolean), named with its kind.
    """
    out = ["* Calibration data, DCM KONSERVIERUNG_FORMAT 2.0, written by hil-calibrate"]
    for key, val in cal.provenance.items():
        out.append(f"* @provenance {key} {quote(val)}")
    out += ["", "KONSERVIERUNG_FORMAT 2.0", ""]
    for key, text in cal.module_header:
        out.append(f"MODULKOPF {key} {quote(text)}" if key else f"MODULKOPF {quote(text)}")
    if cal.module_header:
        out.append("")
    if cal.functions:
        out.append("FUNKTIONEN")
        for name, (version, desc) in cal.functions.items():
            out.append(f"{_IND}FKT {name} {quote(version)} {quote(desc)}")
        out += ["END", ""]
    if cal.variant_criteria:
        out.append("VARIANTENKODIERUNG")
        for name, values in cal.variant_criteria.items():
            out.append(f"{_IND}KRITERIUM {' '.join((name, *values))}")
        out += ["END", ""]
    for label in cal:
        out.extend(_block(label))
        out.append("")
    return "\n".join(out)


# ----------------------------------------------------------------------------------- reader
@dataclass
class _Block:
    keyword: str
    name: str
    line: int
    dims: tuple[int, ...]
    attrs: dict[str, str] = field(default_factory=dict)
    functions: list[str] = field(default_factory=list)
    var: list[tuple[str, str]] = field(default_factory=list)
    sstx: str | None = None
    ssty: str | None = None
    stx: list = field(default_factory=list)
    stx_line: int = 0
    werte: list = field(default_factory=list)
    sty: list = field(default_factory=list)
    sty_lines: list[int] = field(default_factory=list)
    rows: list[list] = field(default_factory=list)
    last: str | None = None  # series a continuation line extends: "x" or "v"
    value_line: int = 0
    text: dict[str, bool] = field(default_factory=dict)  # series ("x", "y", "v") -> is text


def _text_arg(args: list[str | Quoted], kw: str, path: str | None, ln: int) -> str:
    if not args:
        raise FormatError(f"{kw} needs a value", path=path, line=ln)
    if len(args) == 1:
        return str(args[0])
    if any(isinstance(a, Quoted) for a in args):
        raise FormatError(
            f"{kw}: expected one quoted string, got {len(args)} tokens", path=path, line=ln
        )
    return " ".join(args)


def _int(tok: str, what: str, path: str | None, ln: int) -> int:
    if not tok.isdigit() or int(tok) < 1:
        raise FormatError(f"bad {what} {tok!r} (a positive integer is needed)", path=path, line=ln)
    return int(tok)


def _numbers(args: list[str | Quoted], path: str | None, ln: int) -> list[float]:
    for a in args:
        if isinstance(a, Quoted):
            raise FormatError(f"bad number {a!r} (quoted text)", path=path, line=ln)
    return parse_floats(args, path=path, line=ln)


def _var(args: list[str | Quoted], path: str | None, ln: int) -> list[tuple[str, str]]:
    """``VAR`` criteria: ``A=x``, ``A="x y"``, ``A = x``, separated by blanks or commas."""
    text = " ".join(quote(a) if isinstance(a, Quoted) else a for a in args)
    out, pos = [], 0
    while pos < len(text.rstrip()):
        m = _VAR_RE.match(text, pos)
        if not m or m.end() == pos:
            raise FormatError(
                f"bad VAR criteria {text!r}: expected Crit=Value pairs", path=path, line=ln
            )
        pos = m.end()
        val = m.group(2)
        if val is None:  # bare: a comma before the next criterion separates ("A=1, B=2")
            val = m.group(3)
            if val.endswith(",") and len(val) > 1 and pos < len(text.rstrip()):
                val = val[:-1]
        out.append((m.group(1), val))
    if not out:
        raise FormatError("VAR needs Crit=Value criteria", path=path, line=ln)
    return out


def _open(kw: str, args: list[str | Quoted], path: str | None, ln: int) -> _Block:
    if not args or isinstance(args[0], Quoted):
        raise FormatError(f"{kw} needs a label name", path=path, line=ln)
    name = str(args[0])
    rest = [str(a) for a in args[1:]]
    dims: tuple[int, ...] = ()
    if kw in ("FESTWERT", "TEXTSTRING"):
        want, ok = f"{kw} name", not rest
    elif kw == "FESTWERTEBLOCK":
        want = "FESTWERTEBLOCK name nx [@ ny]"
        ok = len(rest) == 1 or (len(rest) == 3 and rest[1] == "@")
        if ok:
            dims = (_int(rest[0], "nx", path, ln),)
            if len(rest) == 3:
                dims += (_int(rest[2], "ny", path, ln),)
    elif kw in _MAPS:
        want, ok = f"{kw} name nx ny", len(rest) == 2
        if ok:
            dims = (_int(rest[0], "nx", path, ln), _int(rest[1], "ny", path, ln))
    else:
        want, ok = f"{kw} name nx", len(rest) == 1
        if ok:
            dims = (_int(rest[0], "nx", path, ln),)
    if not ok:
        raise FormatError(f"bad {kw} header; expected '{want}'", path=path, line=ln)
    return _Block(kw, name, ln, dims)


def _series(b: _Block, series: str, is_text: bool, path: str | None, ln: int) -> None:
    """Refuse a series (x axis, y axis, values) that mixes texts and numbers."""
    was = b.text.setdefault(series, is_text)
    if was != is_text:
        what = {"x": "ST/X and ST_TX/X", "y": "ST/Y and ST_TX/Y", "v": "WERT and TEXT"}[series]
        raise FormatError(
            f"{b.keyword} {b.name!r} mixes {what} (all numbers or all texts)", path=path, line=ln
        )


def _attr(b: _Block, kw: str, args: list[str | Quoted], path: str | None, ln: int) -> None:
    if kw == "FUNKTION":
        if not args or any(isinstance(a, Quoted) for a in args):
            raise FormatError("FUNKTION needs function names", path=path, line=ln)
        b.functions.extend(str(a) for a in args if str(a) not in b.functions)
    elif kw == "VAR":
        b.var.extend(_var(args, path, ln))
    elif kw in b.attrs:
        raise FormatError(f"{kw} given twice in {b.keyword} {b.name!r}", path=path, line=ln)
    else:
        b.attrs[kw] = _text_arg(args, kw, path, ln)
    b.last = None


def _feed(b: _Block, kw: str, args: list[str | Quoted], path: str | None, ln: int) -> None:
    if not (kw in _COMMON or kw in _ALLOWED[b.keyword]):
        if kw in _ATTRS or kw in _VALUES:
            raise FormatError(f"{kw} is not allowed in a {b.keyword} block", path=path, line=ln)
        raise FormatError(f"unknown keyword {kw!r} in {b.keyword} {b.name!r}", path=path, line=ln)
    if kw in _ATTRS:
        _attr(b, kw, args, path, ln)
        return
    is_text = kw in ("TEXT", "ST_TX/X", "ST_TX/Y")
    if b.keyword in ("FESTWERT", "TEXTSTRING"):  # one value (WERT or TEXT)
        if b.werte:
            raise FormatError(f"a second value in {b.keyword} {b.name!r}", path=path, line=ln)
        b.werte = [_text_arg(args, kw, path, ln)] if is_text else _numbers(args, path, ln)
        b.text["v"] = is_text
        b.value_line, b.last = ln, None if is_text else "v"
        return
    vals: list = [str(a) for a in args] if is_text else _numbers(args, path, ln)
    if kw in ("ST/X", "ST_TX/X"):
        if b.stx and b.last != "x":
            raise FormatError(f"{kw} given twice in {b.keyword} {b.name!r}", path=path, line=ln)
        _series(b, "x", is_text, path, ln)
        b.stx_line = b.stx_line or ln
        b.stx.extend(vals)
        b.last = "x"
    elif kw in ("ST/Y", "ST_TX/Y"):
        if len(vals) != 1:
            raise FormatError(f"{kw} takes one breakpoint, got {len(vals)}", path=path, line=ln)
        _series(b, "y", is_text, path, ln)
        b.sty.append(vals[0])
        b.sty_lines.append(ln)
        b.rows.append([])
        b.last = None
    else:  # WERT / TEXT rows
        _series(b, "v", is_text, path, ln)
        if b.keyword in _MAPS:
            if not b.rows:
                raise FormatError(
                    f"{kw} before the first ST/Y in {b.keyword} {b.name!r}", path=path, line=ln
                )
            b.rows[-1].extend(vals)
        else:
            b.value_line = b.value_line or ln
            b.werte.extend(vals)
        b.last = "v"


def _continue(b: _Block, tokens: list[str | Quoted], path: str | None, ln: int) -> None:
    """A line of bare numbers or quoted texts continues the last ST/X or WERT/TEXT row."""
    series = b.last or "v"
    is_text = isinstance(tokens[0], Quoted)
    _series(b, series, is_text, path, ln)
    vals: list = [str(t) for t in tokens] if is_text else _numbers(tokens, path, ln)
    if series == "x":
        b.stx.extend(vals)
    elif b.keyword in _MAPS:
        b.rows[-1].extend(vals)
    else:
        b.werte.extend(vals)


def _close(b: _Block, path: str | None, ln: int) -> Label:
    def err(msg: str, line: int | None = None) -> FormatError:
        return FormatError(f"{b.keyword} {b.name!r}: {msg}", path=path, line=line or b.line)

    a = b.attrs
    common = {
        "long_name": a.get("LANGNAME", ""),
        "display_name": a.get("DISPLAYNAME", ""),
        "function": " ".join(b.functions),
        "variant": variant_text(b.var),
    }
    kw, nv = b.keyword, len(b.werte)
    try:
        if kw in ("FESTWERT", "TEXTSTRING"):
            if nv != 1:
                need = "a TEXT" if kw == "TEXTSTRING" else "exactly one WERT (or a TEXT)"
                raise err(
                    f"needs {need}" if not nv else f"needs one WERT value, got {nv}",
                    b.value_line or ln,
                )
            kind = "text" if kw == "TEXTSTRING" else "value"
            return Label(b.name, kind, b.werte[0], unit=a.get("EINHEIT_W", ""), **common)
        if kw == "FESTWERTEBLOCK":
            count = int(np.prod(b.dims))
            if nv != count:
                raise err(
                    f"header says {' @ '.join(map(str, b.dims))} = {count} values, found {nv}", ln
                )
            arr = np.array(b.werte)
            if len(b.dims) == 2:
                arr = arr.reshape(b.dims[1], b.dims[0])
            return Label(b.name, "value_block", arr, unit=a.get("EINHEIT_W", ""), **common)
        return _close_axes(b, common, err, path, ln)
    except ConfigError as exc:
        raise err(str(exc)) from None


def _close_axes(
    b: _Block, common: dict, err: Callable[..., FormatError], path: str | None, ln: int
) -> Label:
    a, kw, nx = b.attrs, b.keyword, b.dims[0]
    if len(b.stx) != nx:
        raise err(f"header says nx = {nx}, found {len(b.stx)} ST/X values", b.stx_line or ln)
    if kw == "STUETZSTELLENVERTEILUNG":
        return _label(
            b, "axis", b.stx, None, None, a.get("EINHEIT_X", ""), common, b.stx_line, path
        )
    kind_of = _CURVES.get(kw, _MAPS.get(kw))
    if kind_of != "group" and (b.sstx or b.ssty):
        log.warning(
            "%s %r names a shared axis (*SSTX/*SSTY) but is not a GRUPPEN* block; "
            "treating the axis as shared",
            kw,
            b.name,
        )
    x = _axis(b, b.stx, a.get("EINHEIT_X", ""), b.sstx, b.stx_line, path)
    fixed = kind_of == "fixed"
    if kw in _CURVES:
        if len(b.werte) != nx:
            raise err(
                f"header says nx = {nx}, found {len(b.werte)} WERT values", b.value_line or ln
            )
        return _label(
            b, "curve", b.werte, x, None, a.get("EINHEIT_W", ""), common, b.line, path, fixed=fixed
        )
    ny = b.dims[1]
    if len(b.sty) != ny:
        raise err(f"header says ny = {ny}, found {len(b.sty)} ST/Y lines", ln)
    for row, rln, yv in zip(b.rows, b.sty_lines, b.sty, strict=True):
        if len(row) != nx:
            raise err(
                f"the WERT row at ST/Y {yv!r} has {len(row)} values, header says nx = {nx}", rln
            )
    y = _axis(b, b.sty, a.get("EINHEIT_Y", ""), b.ssty, b.sty_lines[0], path)
    return _label(b, "map", b.rows, x, y, a.get("EINHEIT_W", ""), common, b.line, path, fixed=fixed)


def _axis(b: _Block, values: list, unit: str, name: str | None, ln: int, path: str | None) -> Axis:
    try:
        return Axis(values, unit, name)
    except ConfigError as exc:
        raise FormatError(f"{b.keyword} {b.name!r}: {exc}", path=path, line=ln) from None


def _label(
    b: _Block,
    kind: str,
    values: list,
    x: Axis | None,
    y: Axis | None,
    unit: str,
    common: dict[str, str],
    ln: int,
    path: str | None,
    fixed: bool = False,
) -> Label:
    try:
        return Label(b.name, kind, values, x=x, y=y, unit=unit, fixed=fixed, **common)  # type: ignore[arg-type]
    except ConfigError as exc:
        raise FormatError(f"{b.keyword} {b.name!r}: {exc}", path=path, line=ln) from None


def _is_continuation(c: str) -> bool:
    return c.isdigit() or c in '+-"'


def loads(
    text: str, source: str | None = None, *, skip_unsupported: bool = False
) -> CalibrationData:
    """Read DCM text.

    Parameters
    ----------
    text : str
        The file's text.
    source : str, optional
        File name used in error messages.
    skip_unsupported : bool
        Read every label that can be read and list the others (with line and reason) in the
        result's :attr:`~plant.ecu.caldata.CalibrationData.skipped`, each logged as a
        warning. Without it such labels refuse the file, with the same list.

    Raises
    ------
    UnsupportedContentError
        Labels that cannot be read (without ``skip_unsupported``); ``.skipped`` lists them.
    FormatError
        Malformed input, with the line number: missing END, unterminated string, bad
        ``FUNKTIONEN`` or ``VARIANTENKODIERUNG`` entry, a file without content.
    """
    with gc_paused():
        return _Reader(source, skip_unsupported).read(text)


class _Reader:
    """One pass over the lines; label-level faults are collected, structural ones raised."""

    def __init__(self, path: str | None, skip: bool) -> None:
        self.path = path
        self.skip = skip
        self.cal = CalibrationData()
        self.block: _Block | None = None
        self.broken: tuple[str, int] | None = None  # (name, line) of a block being skipped
        self.file_block: tuple[str, int] | None = None  # FUNKTIONEN / VARIANTENKODIERUNG
        self.seen_format = False
        self.content = False
        self.skipped: list[Skipped] = []
        self.groups: list[tuple[Label, int, bool]] = []

    def err(self, msg: str, ln: int) -> FormatError:
        return FormatError(msg, path=self.path, line=ln)

    def read(self, text: str) -> CalibrationData:
        # split on LF only: str.splitlines() would also split quoted text at U+2028, U+0085 ...
        for ln, raw in enumerate(text.split("\n"), start=1):
            line = raw.strip(" \t\r\f\v\ufeff")
            if not line:
                continue
            if line[0] in "*!.":
                self.comment(line, ln)
                continue
            self.content = True
            try:
                self.line(line, ln)
            except FormatError as exc:
                if self.block is None or exc.line is None:
                    raise
                self.fault(self.block.name, exc.line, bare_message(exc))
        return self.finish()

    def fault(self, name: str, ln: int, message: str) -> None:
        """A label that cannot be read: remember it and skip the rest of its block."""
        self.skipped.append(Skipped(name, ln, message))
        if self.block is not None:
            self.broken = (self.block.name, self.block.line)
            self.block = None

    def comment(self, line: str, ln: int) -> None:
        b = self.block
        if b is not None and line.startswith(("*SSTX", "*SSTY")):
            parts = line[5:].split()
            if len(parts) != 1:
                self.fault(b.name, ln, f"{line[:5]} needs one axis name")
            elif line.startswith("*SSTX"):
                b.sstx = parts[0]
            else:
                b.ssty = parts[0]
        elif b is None and self.broken is None and line.startswith("* @provenance"):
            toks = tokenize(line[len("* @provenance") :], path=self.path, lineno=ln)
            if len(toks) != 2 or not isinstance(toks[1], Quoted):
                raise self.err("provenance comment must be '* @provenance key \"value\"'", ln)
            try:
                self.cal.set_provenance(str(toks[0]), str(toks[1]))
            except ConfigError as exc:
                raise self.err(str(exc), ln) from None

    def line(self, line: str, ln: int) -> None:
        b = self.block
        if b is not None and b.last is not None and _is_continuation(line[0]):
            _continue(b, tokenize(line, path=self.path, lineno=ln), self.path, ln)
            return
        toks = tokenize(line, path=self.path, lineno=ln)
        kw, args = str(toks[0]), toks[1:]
        if isinstance(toks[0], Quoted):
            raise self.err(f"unexpected text {kw!r} where a keyword is expected", ln)
        if self.file_block is not None:
            self.file_entry(kw, args, ln)
        elif self.broken is not None:
            if kw in _BLOCKS or kw in _FILE_BLOCKS:  # an unknown block had no END
                self.broken = None
                self.top(kw, args, ln)
            elif kw == "END":
                self.broken = None
        elif b is not None:
            if kw == "END":
                self.close(b, ln)
            elif kw in _BLOCKS or kw in (*_FILE_BLOCKS, "KONSERVIERUNG_FORMAT", "MODULKOPF"):
                self.block = None  # structural: refuses the file, skipping or not
                raise FormatError(
                    f"{kw} inside {b.keyword} {b.name!r} (opened at line {b.line}): missing END",
                    path=self.path,
                    line=ln,
                )
            else:
                _feed(b, kw, args, self.path, ln)
        else:
            self.top(kw, args, ln)

    def close(self, b: _Block, ln: int) -> None:
        self.block = None
        try:
            label = _close(b, self.path, ln)
            try:
                self.cal.add(label)
            except ConfigError as exc:
                raise self.err(str(exc), b.line) from None
        except FormatError as exc:
            self.fault(b.name, exc.line or b.line, bare_message(exc))
            return
        if b.keyword.startswith("GRUPPEN"):
            self.groups.append((label, b.line, bool(b.sstx or b.ssty)))

    def top(self, kw: str, args: list[str | Quoted], ln: int) -> None:
        if kw == "KONSERVIERUNG_FORMAT":
            if self.seen_format or len(args) != 1:
                raise self.err("bad KONSERVIERUNG_FORMAT line", ln)
            if str(args[0]).split(".")[0] not in ("1", "2"):
                raise self.err(f"unsupported KONSERVIERUNG_FORMAT {args[0]}", ln)
            self.seen_format = True
        elif kw == "MODULKOPF":
            self.module_header(args, ln)
        elif kw in _FILE_BLOCKS:
            self.file_block = (kw, ln)
        elif kw in _BLOCKS:
            try:
                self.block = _open(kw, args, self.path, ln)
            except FormatError as exc:
                self.fault(str(args[0]) if args else kw, ln, bare_message(exc))
                self.broken = (kw, ln)
        elif kw == "END":
            raise self.err("END without an open block", ln)
        else:
            name = str(args[0]) if args else kw
            self.fault(name, ln, f"unknown keyword {kw!r}")
            self.broken = (name, ln)

    def module_header(self, args: list[str | Quoted], ln: int) -> None:
        if args and not isinstance(args[0], Quoted):
            key, rest = str(args[0]), args[1:]
        else:
            key, rest = "", args
        text = _text_arg(rest, "MODULKOPF", self.path, ln) if rest else ""
        try:
            self.cal.add_module_header(key, text)
        except ConfigError as exc:
            raise self.err(str(exc), ln) from None

    def file_entry(self, kw: str, args: list[str | Quoted], ln: int) -> None:
        block, _ = self.file_block  # type: ignore[misc]
        if kw == "END":
            self.file_block = None
            return
        try:
            if block == "FUNKTIONEN" and kw == "FKT":
                if len(args) not in (1, 2, 3) or isinstance(args[0], Quoted):
                    raise self.err('FKT needs: name ["version" ["description"]]', ln)
                strs = [str(a) for a in args[1:]] + ["", ""]
                self.cal.add_function(str(args[0]), strs[0], strs[1])
            elif block == "VARIANTENKODIERUNG" and kw == "KRITERIUM":
                if not args or any(isinstance(a, Quoted) for a in args[:1]):
                    raise self.err("KRITERIUM needs: name value ...", ln)
                self.cal.add_variant_criterion(str(args[0]), [str(a) for a in args[1:]])
            else:
                raise self.err(f"unknown keyword {kw!r} in the {block} block", ln)
        except ConfigError as exc:
            raise self.err(str(exc), ln) from None

    def finish(self) -> CalibrationData:
        if self.block is not None:
            b = self.block
            raise self.err(
                f"{b.keyword} {b.name!r} opened at line {b.line} has no END (truncated file?)",
                b.line,
            )
        if self.file_block is not None:
            kw, ln = self.file_block
            raise self.err(f"{kw} block opened at line {ln} has no END", ln)
        if not self.content:
            raise self.err("empty file: no DCM content (only blanks and comments)", 1)
        if self.skipped and not self.skip:
            raise UnsupportedContentError(self.skipped, path=self.path)
        for s in self.skipped:
            log.warning(
                "%sline %d: skipped label %r: %s",
                f"{self.path}, " if self.path else "",
                s.line,
                s.name,
                s.reason,
            )
        _name_unnamed_groups(self.cal, self.groups)
        self.cal.skipped = list(self.skipped)
        return self.cal


def _name_unnamed_groups(cal: CalibrationData, groups: list[tuple[Label, int, bool]]) -> None:
    """A GRUPPEN* block without *SSTX/*SSTY: find its shared axis by its breakpoints."""
    axes = [lab for lab in cal if lab.kind == "axis"]
    for label, ln, named in groups:
        if named:
            continue
        for attr in ("x", "y"):
            ax = getattr(label, attr)
            if ax is None:
                continue
            hits = [
                a
                for a in axes
                if np.shape(a.value) == ax.values.shape
                and np.array_equal(a.value, ax.values)
                and a.unit == ax.unit
            ]
            if len(hits) == 1:
                setattr(label, attr, Axis(ax.values, ax.unit, hits[0].name))
            else:
                log.warning(
                    "line %d: %s %r: cannot tell which shared axis its %s axis is "
                    "(%d candidates); keeping it private",
                    ln,
                    label.kind,
                    label.name,
                    attr,
                    len(hits),
                )
