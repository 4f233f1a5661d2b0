"""DCM (DAMOS "Konservierung", ``KONSERVIERUNG_FORMAT 2.0``) reader and writer.

Blocks written and read:

============================  ==============================================================
label kind                    DCM block
============================  ==============================================================
value                         ``FESTWERT name`` with ``WERT v``
text                          ``FESTWERT name`` with ``TEXT "string"``
value_block                   ``FESTWERTEBLOCK name nx [@ ny]`` with ``WERT`` rows
curve                         ``KENNLINIE`` / ``FESTKENNLINIE`` (fixed) / ``GRUPPENKENNLINIE``
                              (shared axis) ``name nx`` with ``ST/X`` and ``WERT``
map                           ``KENNFELD`` / ``FESTKENNFELD`` / ``GRUPPENKENNFELD``
                              ``name nx ny`` with ``ST/X``, then ``ST/Y y`` + ``WERT`` row per y
axis                          ``STUETZSTELLENVERTEILUNG name nx`` with ``ST/X``
boolean                       not representable: writing one raises :class:`FormatError`
============================  ==============================================================

Attributes ``LANGNAME``, ``DISPLAYNAME``, ``FUNKTION``, ``VAR``, ``EINHEIT_X/Y/W``; the
``FUNKTIONEN`` block (``FKT name "version" "description"``). Comment lines start with ``*``,
``!`` or ``.``. Two comment forms carry data (other tools ignore them): ``*SSTX name`` /
``*SSTY name`` inside a ``GRUPPEN*`` block name its shared axes (as INCA writes them), and
``* @provenance key "value"`` lines in the header carry the provenance.

Rows of ``ST/X`` and ``WERT`` are written 6 values a line (each line repeating its keyword);
the reader also accepts continuation lines of bare numbers. Numbers are written with ``repr``
so a round trip is exact. Quoted strings use backslash escapes for ``\\ " \\n \\r \\t``.

The reader is tolerant of whitespace and wrapping and strict about structure: errors are
:class:`~plant.errors.FormatError` with the 1-based line number.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from plant.ecu.caldata import Axis, CalibrationData, Label
from plant.ecu.formats._common import (
    Quoted,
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
_BLOCKS = ("FESTWERT", "FESTWERTEBLOCK", "STUETZSTELLENVERTEILUNG", *_CURVES, *_MAPS)
_ATTRS = ("LANGNAME", "DISPLAYNAME", "FUNKTION", "VAR", "EINHEIT_X", "EINHEIT_Y", "EINHEIT_W")
_ALLOWED = {
    "FESTWERT": {"WERT", "TEXT", "EINHEIT_W"},
    "FESTWERTEBLOCK": {"WERT", "EINHEIT_W"},
    "STUETZSTELLENVERTEILUNG": {"ST/X", "EINHEIT_X"},
    **{k: {"ST/X", "WERT", "EINHEIT_X", "EINHEIT_W"} for k in _CURVES},
    **{k: {"ST/X", "ST/Y", "WERT", "EINHEIT_X", "EINHEIT_Y", "EINHEIT_W"} for k in _MAPS},
}
_COMMON = {"LANGNAME", "DISPLAYNAME", "FUNKTION", "VAR"}


# ----------------------------------------------------------------------------------- writer
def _rows(keyword: str, values: list[float]) -> list[str]:
    out = []
    for i in range(0, len(values), PER_LINE):
        out.append(f"{_IND}{keyword} " + " ".join(map(repr, values[i : i + PER_LINE])))
    return out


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


def _block(label: Label) -> list[str]:
    k = label.kind
    n = label.name
    if k == "boolean":
        raise FormatError(
            f"DCM cannot carry label {n!r} of kind 'boolean' (DCM has no "
            "boolean type); write it as cdfx, csv or json, or make it a value"
        )
    if label.variant and (label.variant != label.variant.strip() or '"' in label.variant):
        raise FormatError(
            f"DCM cannot carry the variant {label.variant!r} of label {n!r} "
            "(leading/trailing blanks or quotes)"
        )
    if k in ("value", "text"):
        lines = [f"FESTWERT {n}", *_attrs(label), f"{_IND}EINHEIT_W {quote(label.unit)}"]
        if k == "value":
            lines.append(f"{_IND}WERT {fmt_float(label.value)}")  # type: ignore[arg-type]
        else:
            lines.append(f"{_IND}TEXT {quote(label.value)}")  # type: ignore[arg-type]
    elif k == "value_block":
        arr = np.asarray(label.value)
        head = (
            f"FESTWERTEBLOCK {n} {arr.shape[0]}"
            if arr.ndim == 1
            else f"FESTWERTEBLOCK {n} {arr.shape[1]} @ {arr.shape[0]}"
        )
        lines = [head, *_attrs(label), f"{_IND}EINHEIT_W {quote(label.unit)}"]
        for row in np.atleast_2d(arr).tolist():
            lines.extend(_rows("WERT", row))
    elif k == "axis":
        arr = np.asarray(label.value)
        lines = [
            f"STUETZSTELLENVERTEILUNG {n} {arr.size}",
            *_attrs(label),
            f"{_IND}EINHEIT_X {quote(label.unit)}",
            *_rows("ST/X", arr.tolist()),
        ]
    else:
        x, y = label.x, label.y
        if x is None:  # cannot happen for a valid Label
            raise FormatError(f"label {n!r}: {k} without an x axis")
        shared = [a for a in (x, y) if a is not None and a.name]
        prefix = "GRUPPEN" if shared else ("FEST" if label.fixed else "")
        if k == "curve":
            lines = [
                f"{prefix}KENNLINIE {n} {len(x)}",
                *_attrs(label),
                f"{_IND}EINHEIT_X {quote(x.unit)}",
                f"{_IND}EINHEIT_W {quote(label.unit)}",
            ]
            if x.name:
                lines.append(f"*SSTX {x.name}")
            lines.extend(_rows("ST/X", x.values.tolist()))
            lines.extend(_rows("WERT", np.asarray(label.value).tolist()))
        else:
            if y is None:
                raise FormatError(f"label {n!r}: map without a y axis")
            lines = [
                f"{prefix}KENNFELD {n} {len(x)} {len(y)}",
                *_attrs(label),
                f"{_IND}EINHEIT_X {quote(x.unit)}",
                f"{_IND}EINHEIT_Y {quote(y.unit)}",
                f"{_IND}EINHEIT_W {quote(label.unit)}",
            ]
            if x.name:
                lines.append(f"*SSTX {x.name}")
            if y.name:
                lines.append(f"*SSTY {y.name}")
            lines.extend(_rows("ST/X", x.values.tolist()))
            for yv, row in zip(y.values.tolist(), np.asarray(label.value).tolist(), strict=True):
                lines.append(f"{_IND}ST/Y {yv!r}")
                lines.extend(_rows("WERT", row))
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
    if cal.functions:
        out.append("FUNKTIONEN")
        for name, (version, desc) in cal.functions.items():
            out.append(f"{_IND}FKT {name} {quote(version)} {quote(desc)}")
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
    sstx: str | None = None
    ssty: str | None = None
    stx: list[float] = field(default_factory=list)
    stx_line: int = 0
    werte: list[float] = field(default_factory=list)
    text: str | None = None
    sty: list[float] = field(default_factory=list)
    sty_lines: list[int] = field(default_factory=list)
    rows: list[list[float]] = field(default_factory=list)
    last: str | None = None  # keyword a continuation line of numbers extends
    value_line: int = 0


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


def _open(kw: str, args: list[str | Quoted], path: str | None, ln: int) -> _Block:
    if not args or isinstance(args[0], Quoted):
        raise FormatError(f"{kw} needs a label name", path=path, line=ln)
    name = str(args[0])
    rest = [str(a) for a in args[1:]]
    if kw == "FESTWERT":
        want = "FESTWERT name"
        dims: tuple[int, ...] = ()
        ok = not rest
    elif kw == "FESTWERTEBLOCK":
        want = "FESTWERTEBLOCK name nx [@ ny]"
        ok = len(rest) == 1 or (len(rest) == 3 and rest[1] == "@")
        dims = (
            (
                (_int(rest[0], "nx", path, ln),)
                if len(rest) == 1
                else (_int(rest[0], "nx", path, ln), _int(rest[2], "ny", path, ln))
            )
            if ok
            else ()
        )
    elif kw in _MAPS:
        want = f"{kw} name nx ny"
        ok = len(rest) == 2
        dims = (_int(rest[0], "nx", path, ln), _int(rest[1], "ny", path, ln)) if ok else ()
    else:
        want = f"{kw} name nx"
        ok = len(rest) == 1
        dims = (_int(rest[0], "nx", path, ln),) if ok else ()
    if not ok:
        raise FormatError(f"bad {kw} header; expected '{want}'", path=path, line=ln)
    return _Block(kw, name, ln, dims)


def _feed(b: _Block, kw: str, args: list[str | Quoted], path: str | None, ln: int) -> None:
    if kw in _COMMON or kw in _ALLOWED[b.keyword]:
        pass
    elif kw in _ATTRS or kw in ("WERT", "TEXT", "ST/X", "ST/Y"):
        raise FormatError(f"{kw} is not allowed in a {b.keyword} block", path=path, line=ln)
    else:
        raise FormatError(f"unknown keyword {kw!r} in {b.keyword} {b.name!r}", path=path, line=ln)
    if kw in _ATTRS:
        if kw in b.attrs:
            raise FormatError(f"{kw} given twice in {b.keyword} {b.name!r}", path=path, line=ln)
        if kw == "VAR":
            b.attrs[kw] = " ".join(str(a) for a in args)
        else:
            b.attrs[kw] = _text_arg(args, kw, path, ln)
        b.last = None
        return
    if kw == "TEXT":
        if b.text is not None or b.werte:
            raise FormatError(f"a second value in FESTWERT {b.name!r}", path=path, line=ln)
        b.text = _text_arg(args, kw, path, ln)
        b.value_line = ln
        b.last = None
        return
    nums = _numbers(args, path, ln)
    if kw == "ST/X":
        if b.stx and b.last != "ST/X":
            raise FormatError(f"ST/X given twice in {b.keyword} {b.name!r}", path=path, line=ln)
        if not b.stx:
            b.stx_line = ln
        b.stx.extend(nums)
        b.last = "ST/X"
    elif kw == "ST/Y":
        if len(nums) != 1:
            raise FormatError(f"ST/Y takes one breakpoint, got {len(nums)}", path=path, line=ln)
        b.sty.append(nums[0])
        b.sty_lines.append(ln)
        b.rows.append([])
        b.last = None
    else:  # WERT
        if b.keyword == "FESTWERT" and (b.text is not None or b.werte):
            raise FormatError(f"a second value in FESTWERT {b.name!r}", path=path, line=ln)
        if b.keyword in _MAPS:
            if not b.rows:
                raise FormatError(
                    f"WERT before the first ST/Y in {b.keyword} {b.name!r}", path=path, line=ln
                )
            b.rows[-1].extend(nums)
        else:
            if not b.werte:
                b.value_line = ln
            b.werte.extend(nums)
        b.last = "WERT"


def _continue(b: _Block, tokens: list[str | Quoted], path: str | None, ln: int) -> None:
    nums = _numbers(tokens, path, ln)
    if b.last == "ST/X":
        b.stx.extend(nums)
    elif b.keyword in _MAPS:
        b.rows[-1].extend(nums)
    else:
        b.werte.extend(nums)


def _close(b: _Block, path: str | None, ln: int) -> Label:
    def err(msg: str, line: int | None = None) -> FormatError:
        return FormatError(f"{b.keyword} {b.name!r}: {msg}", path=path, line=line or b.line)

    a = b.attrs
    func = a.get("FUNKTION", "")
    if len(func.split()) > 1:
        raise err(f"more than one FUNKTION ({func}) is not supported")
    common = {
        "long_name": a.get("LANGNAME", ""),
        "display_name": a.get("DISPLAYNAME", ""),
        "function": func,
        "variant": a.get("VAR", ""),
    }
    kw = b.keyword
    try:
        if kw == "FESTWERT":
            if b.text is not None:
                return Label(b.name, "text", b.text, unit=a.get("EINHEIT_W", ""), **common)
            if len(b.werte) != 1:
                raise err(
                    "needs exactly one WERT (or a TEXT)"
                    if not b.werte
                    else f"needs one WERT value, got {len(b.werte)}",
                    b.value_line or ln,
                )
            return Label(b.name, "value", b.werte[0], unit=a.get("EINHEIT_W", ""), **common)
        if kw == "FESTWERTEBLOCK":
            count = int(np.prod(b.dims))
            if len(b.werte) != count:
                raise err(
                    f"header says {' @ '.join(map(str, b.dims))} = {count} values, "
                    f"found {len(b.werte)}",
                    ln,
                )
            arr = np.array(b.werte, dtype=float)
            if len(b.dims) == 2:
                arr = arr.reshape(b.dims[1], b.dims[0])
            return Label(b.name, "value_block", arr, unit=a.get("EINHEIT_W", ""), **common)
        nx = b.dims[0]
        if len(b.stx) != nx:
            raise err(f"header says nx = {nx}, found {len(b.stx)} ST/X values", b.stx_line or ln)
        if kw == "STUETZSTELLENVERTEILUNG":
            return _label(
                b, "axis", b.stx, None, None, a.get("EINHEIT_X", ""), common, b.stx_line, path
            )
        kind_of = _CURVES.get(kw, _MAPS.get(kw))
        fixed = kind_of == "fixed"
        if kind_of != "group" and (b.sstx or b.ssty):
            log.warning(
                "%s %r names a shared axis (*SSTX/*SSTY) but is not a GRUPPEN* block; "
                "treating the axis as shared",
                kw,
                b.name,
            )
        x = _axis(b, b.stx, a.get("EINHEIT_X", ""), b.sstx, b.stx_line, path)
        if kw in _CURVES:
            if len(b.werte) != nx:
                raise err(
                    f"header says nx = {nx}, found {len(b.werte)} WERT values", b.value_line or ln
                )
            return _label(
                b,
                "curve",
                b.werte,
                x,
                None,
                a.get("EINHEIT_W", ""),
                common,
                b.line,
                path,
                fixed=fixed,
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
        return _label(
            b, "map", b.rows, x, y, a.get("EINHEIT_W", ""), common, b.line, path, fixed=fixed
        )
    except ConfigError as exc:
        raise err(str(exc)) from None


def _axis(
    b: _Block, values: list[float], unit: str, name: str | None, ln: int, path: str | None
) -> Axis:
    try:
        return Axis(np.array(values, dtype=float), unit, name)
    except ConfigError as exc:
        raise FormatError(f"{b.keyword} {b.name!r}: {exc}", path=path, line=ln) from None


def _label(
    b: _Block,
    kind: str,
    values: object,
    x: Axis | None,
    y: Axis | None,
    unit: str,
    common: dict[str, str],
    ln: int,
    path: str | None,
    fixed: bool = False,
) -> Label:
    try:
        return Label(
            b.name,
            kind,
            np.array(values, dtype=float),
            x=x,
            y=y,  # type: ignore[arg-type]
            unit=unit,
            fixed=fixed,
            **common,
        )
    except ConfigError as exc:
        raise FormatError(f"{b.keyword} {b.name!r}: {exc}", path=path, line=ln) from None


def _is_number_start(c: str) -> bool:
    return c.isdigit() or c in "+-"


def loads(text: str, source: str | None = None) -> CalibrationData:
    """Read DCM text.

    Parameters
    ----------
    text : str
        The file's text.
    source : str, optional
        File name used in error messages.

    Raises
    ------
    FormatError
        Malformed input, with the line number: unknown keyword, missing END, bad number,
        value count not matching the axes, non-increasing axis, duplicate label.
    """
    with gc_paused():
        return _loads(text, source)


def _loads(text: str, path: str | None) -> CalibrationData:
    cal = CalibrationData()
    block: _Block | None = None
    in_funcs: int | None = None
    seen_format = False
    group_blocks: list[tuple[Label, int, bool]] = []
    # split on LF only: str.splitlines() would also split quoted text at U+2028, U+0085 ...
    for ln, raw in enumerate(text.split("\n"), start=1):
        line = raw.strip(" \t\r\f\v")
        if not line:
            continue
        c = line[0]
        if c in "*!.":
            if block is not None and line.startswith(("*SSTX", "*SSTY")):
                parts = line[5:].split()
                if len(parts) != 1:
                    raise FormatError(f"{line[:5]} needs one axis name", path=path, line=ln)
                if line.startswith("*SSTX"):
                    block.sstx = parts[0]
                else:
                    block.ssty = parts[0]
            elif block is None and line.startswith("* @provenance"):
                toks = tokenize(line[len("* @provenance") :], path=path, lineno=ln)
                if len(toks) != 2 or not isinstance(toks[1], Quoted):
                    raise FormatError(
                        "provenance comment must be '* @provenance key \"value\"'",
                        path=path,
                        line=ln,
                    )
                try:
                    cal.set_provenance(str(toks[0]), str(toks[1]))
                except ConfigError as exc:
                    raise FormatError(str(exc), path=path, line=ln) from None
            continue
        if block is not None and _is_number_start(c) and block.last is not None:
            _continue(block, tokenize(line, path=path, lineno=ln), path, ln)
            continue
        toks = tokenize(line, path=path, lineno=ln)
        kw = str(toks[0])
        if isinstance(toks[0], Quoted):
            raise FormatError(
                f"unexpected text {kw!r} where a keyword is expected", path=path, line=ln
            )
        args = toks[1:]
        if in_funcs is not None:
            if kw == "END":
                in_funcs = None
            elif kw == "FKT":
                if len(args) not in (1, 2, 3) or isinstance(args[0], Quoted):
                    raise FormatError(
                        'FKT needs: name ["version" ["description"]]', path=path, line=ln
                    )
                strs = [str(a) for a in args[1:]] + ["", ""]
                try:
                    cal.add_function(str(args[0]), strs[0], strs[1])
                except ConfigError as exc:
                    raise FormatError(str(exc), path=path, line=ln) from None
            else:
                raise FormatError(
                    f"unknown keyword {kw!r} in the FUNKTIONEN block", path=path, line=ln
                )
            continue
        if block is not None:
            if kw == "END":
                label = _close(block, path, ln)
                _add(cal, label, path, block.line)
                if block.keyword.startswith("GRUPPEN"):
                    group_blocks.append((label, block.line, bool(block.sstx or block.ssty)))
                block = None
            elif kw in _BLOCKS or kw in ("FUNKTIONEN", "KONSERVIERUNG_FORMAT"):
                raise FormatError(
                    f"{kw} inside {block.keyword} {block.name!r} (opened at "
                    f"line {block.line}): missing END",
                    path=path,
                    line=ln,
                )
            else:
                _feed(block, kw, args, path, ln)
            continue
        if kw == "KONSERVIERUNG_FORMAT":
            if seen_format or len(args) != 1:
                raise FormatError("bad KONSERVIERUNG_FORMAT line", path=path, line=ln)
            if str(args[0]).split(".")[0] not in ("1", "2"):
                raise FormatError(f"unsupported KONSERVIERUNG_FORMAT {args[0]}", path=path, line=ln)
            seen_format = True
        elif kw == "FUNKTIONEN":
            in_funcs = ln
        elif kw in _BLOCKS:
            block = _open(kw, args, path, ln)
        elif kw == "END":
            raise FormatError("END without an open block", path=path, line=ln)
        else:
            raise FormatError(f"unknown keyword {kw!r}", path=path, line=ln)
    if block is not None:
        raise FormatError(
            f"{block.keyword} {block.name!r} opened at line {block.line} has no "
            "END (truncated file?)",
            path=path,
            line=block.line,
        )
    if in_funcs is not None:
        raise FormatError(
            f"FUNKTIONEN block opened at line {in_funcs} has no END", path=path, line=in_funcs
        )
    _name_unnamed_groups(cal, group_blocks)
    return cal


def _add(cal: CalibrationData, label: Label, path: str | None, ln: int) -> None:
    try:
        cal.add(label)
    except ConfigError as exc:
        raise FormatError(str(exc), path=path, line=ln) from None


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
