"""Calibration data file formats: a name -> codec registry (cantools style).

=========  ===============  ===========================================================
name       suffixes         format
=========  ===============  ===========================================================
``dcm``    ``.dcm``         DAMOS DCM, KONSERVIERUNG_FORMAT 2.0 (:mod:`.dcm`)
``cdfx``   ``.cdfx .cdf``   ASAM CDF 2.0 XML, MSRSW / CDF20 (:mod:`.cdfx`)
``csv``    ``.csv``         long-format CSV carrying every label kind (:mod:`.csvfmt`)
``json``   ``.json``        versioned JSON schema, floats exact (:mod:`.jsonfmt`)
=========  ===============  ===========================================================

Each codec module has ``NAME``, ``SUFFIXES``, ``KINDS`` (label kinds it carries),
``dumps(cal) -> str`` and ``loads(text, source=None) -> CalibrationData``. Loaders in layers:
:func:`load_file` -> :func:`load` -> :func:`loads`; writers :func:`dumps` -> :func:`dump` ->
:func:`dump_file` (atomic: a temporary file in the same directory, then ``os.replace``).
Codec modules are imported on first use.
"""

from __future__ import annotations

import importlib
import logging
import os
from pathlib import Path
from types import ModuleType
from typing import IO, Protocol, cast

from plant.ecu.caldata import CalibrationData
from plant.ecu.formats._common import Skipped, UnsupportedContentError
from plant.errors import ConfigError, FormatError, UnknownNameError
from plant.fileio import atomic_write_bytes

log = logging.getLogger(__name__)

__all__ = [
    "FORMATS",
    "Codec",
    "FormatError",
    "Skipped",
    "UnsupportedContentError",
    "codec",
    "dump",
    "dump_file",
    "dumps",
    "format_for_path",
    "load",
    "load_file",
    "loads",
]

#: Format name -> codec module (imported lazily).
FORMATS: dict[str, str] = {
    "dcm": "plant.ecu.formats.dcm",
    "cdfx": "plant.ecu.formats.cdfx",
    "csv": "plant.ecu.formats.csvfmt",
    "json": "plant.ecu.formats.jsonfmt",
}

_SUFFIXES: dict[str, str] = {
    ".dcm": "dcm",
    ".cdfx": "cdfx",
    ".cdf": "cdfx",
    ".csv": "csv",
    ".json": "json",
}


class Codec(Protocol):
    """What a codec module provides."""

    NAME: str
    SUFFIXES: tuple[str, ...]
    KINDS: tuple[str, ...]

    def dumps(self, cal: CalibrationData) -> str:  # pragma: no cover - protocol
        """Serialise."""

    def loads(self, text: str, source: str | None = None) -> CalibrationData:  # pragma: no cover
        """Parse."""


def codec(fmt: str) -> Codec:
    """The codec for format name ``fmt``.

    Raises
    ------
    UnknownNameError
        ``fmt`` is not a registered format (the message lists the valid ones).
    """
    key = fmt.lower() if isinstance(fmt, str) else fmt
    if key not in FORMATS:
        raise UnknownNameError("calibration format", str(fmt), FORMATS)
    module: ModuleType = importlib.import_module(FORMATS[key])
    return cast(Codec, module)


def format_for_path(path: str | os.PathLike[str]) -> str:
    """The format name implied by a file's suffix (``.dcm``, ``.cdfx``/``.cdf``, ``.csv``,
    ``.json``).

    Raises
    ------
    UnknownNameError
        The suffix is not one of a registered format.
    """
    suffix = Path(path).suffix.lower()
    if suffix not in _SUFFIXES:
        raise UnknownNameError(
            f"calibration file suffix (of {os.fspath(path)!r})", suffix or "(none)", _SUFFIXES
        )
    return _SUFFIXES[suffix]


def dumps(cal: CalibrationData, fmt: str) -> str:
    """Serialise ``cal`` in format ``fmt``.

    Raises
    ------
    UnknownNameError
        Unknown format.
    FormatError
        The format cannot carry one of the labels (named with its kind).
    """
    if not isinstance(cal, CalibrationData):
        raise ConfigError(f"expected CalibrationData, got {type(cal).__name__}")
    return codec(fmt).dumps(cal)


#: Codecs that can read a file partially (``skip_unsupported``).
PARTIAL = ("dcm", "cdfx")


def loads(
    text: str | bytes,
    fmt: str,
    source: str | None = None,
    *,
    skip_unsupported: bool = False,
    encoding: str | None = None,
) -> CalibrationData:
    """Parse calibration data in format ``fmt`` (``source`` names the file in errors).

    Parameters
    ----------
    skip_unsupported : bool
        DCM and CDFX: read every label that can be read; the others are listed (name, line
        or element, reason) in the result's ``skipped`` and logged. Without it such labels
        refuse the file with :class:`~plant.ecu.formats._common.UnsupportedContentError`
        listing them all. The other formats refuse any fault either way.
    encoding : str, optional
        Text encoding of ``bytes`` input (``utf-8``, ``latin-1``, ``gbk`` ...), overriding
        the detection (a BOM, else UTF-8, else GBK if it decodes as such and has CJK text,
        else Latin-1; a warning names a guessed encoding). XML declares its own encoding.
    """
    c = codec(fmt)
    if isinstance(text, bytes) and c.NAME != "cdfx":
        text = _decode(text, source, encoding)
    if c.NAME in PARTIAL:
        return c.loads(text, source=source, skip_unsupported=skip_unsupported)  # type: ignore[arg-type, call-arg]
    return c.loads(text, source=source)  # type: ignore[arg-type]


def load(
    fp: IO[str] | IO[bytes], fmt: str, source: str | None = None, **options: object
) -> CalibrationData:
    """Read calibration data from an open file (``options`` as for :func:`loads`)."""
    return loads(fp.read(), fmt, source=source or getattr(fp, "name", None), **options)  # type: ignore[arg-type]


def dump(cal: CalibrationData, fp: IO[str], fmt: str) -> None:
    """Write calibration data to an open text file."""
    fp.write(dumps(cal, fmt))


_BOMS = ((b"\xef\xbb\xbf", "utf-8"), (b"\xff\xfe", "utf-16-le"), (b"\xfe\xff", "utf-16-be"))


def _decode(data: bytes, source: str | None, encoding: str | None = None) -> str:
    what = source or "calibration data"
    if encoding:
        try:
            return data.decode(encoding).lstrip("\ufeff")
        except LookupError:
            raise ConfigError(f"unknown text encoding {encoding!r}", key="encoding") from None
        except UnicodeDecodeError as exc:
            line = data[: exc.start].count(b"\n") + 1
            raise FormatError(
                f"not valid {encoding} at byte {exc.start} ({exc.reason})", path=source, line=line
            ) from None
    for bom, enc in _BOMS:
        if data.startswith(bom):
            return _decode_as(data[len(bom) :], enc, source)
    if b"\x00" in data[:4096]:
        enc = _utf16_without_bom(data[:4096])
        if enc is None:
            raise FormatError(
                "holds NUL bytes: a binary file, not calibration text", path=source, line=1
            )
        log.warning("%s has no byte-order mark; reading it as %s", what, enc.upper())
        return _decode_as(data, enc, source)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        pass
    try:
        text = data.decode("gbk")
    except UnicodeDecodeError:
        text = ""
    if any("\u4e00" <= ch <= "\u9fff" for ch in text):
        log.warning("%s is not UTF-8; reading it as GBK (force another with --encoding)", what)
        return text
    log.warning("%s is not UTF-8; reading it as Latin-1 (force another with --encoding)", what)
    return data.decode("latin-1")


def _utf16_without_bom(head: bytes) -> str | None:
    """``utf-16-le`` / ``utf-16-be`` when ``head`` looks like ASCII-range text in UTF-16
    (every second byte NUL), else None."""
    even, odd = head[0::2], head[1::2]
    if not even or not odd:
        return None
    zero_even, zero_odd = even.count(0) / len(even), odd.count(0) / len(odd)
    if zero_odd > 0.9 and zero_even < 0.1:
        return "utf-16-le"
    if zero_even > 0.9 and zero_odd < 0.1:
        return "utf-16-be"
    return None


def _decode_as(data: bytes, enc: str, source: str | None) -> str:
    try:
        return data.decode(enc)
    except UnicodeDecodeError as exc:
        raise FormatError(
            f"not valid {enc.upper()} at byte {exc.start} ({exc.reason})", path=source
        ) from None


def load_file(
    path: str | os.PathLike[str],
    fmt: str | None = None,
    *,
    skip_unsupported: bool = False,
    encoding: str | None = None,
    allow_empty: bool = False,
) -> CalibrationData:
    """Read a calibration file; the format is taken from the suffix unless ``fmt`` is given.

    ``skip_unsupported`` and ``encoding`` as for :func:`loads`. A file without a single
    label is refused unless ``allow_empty`` (a careless export or a truncated copy would
    otherwise pass as a calibration).

    Raises
    ------
    FileNotFoundError
        No such file.
    UnknownNameError
        Unknown format or suffix.
    FormatError
        Malformed content (with the line or element path), or no label at all.
    """
    p = Path(path)
    name = fmt or format_for_path(p)
    codec(name)  # validate the name before touching the file
    data = p.read_bytes()
    cal = loads(data, name, source=str(p), skip_unsupported=skip_unsupported, encoding=encoding)
    if not len(cal) and not allow_empty:
        why = f" (all {len(cal.skipped)} were skipped)" if cal.skipped else ""
        raise FormatError(f"the calibration holds no labels{why}", path=str(p))
    return cal


def dump_file(cal: CalibrationData, path: str | os.PathLike[str], fmt: str | None = None) -> Path:
    """Write ``cal`` to ``path`` atomically (temporary file in the same directory, then rename).

    The whole file is serialised before anything is written, so an error (a label the
    format cannot carry) leaves no file behind and an existing file untouched.

    Returns
    -------
    Path
        The path written.
    """
    p = Path(path)
    name = fmt or format_for_path(p)
    text = dumps(cal, name)
    data = text.encode("utf-8")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise FileNotFoundError(f"directory {str(parent)!r} does not exist (writing {p})")
    atomic_write_bytes(p, data)
    log.info("wrote %d labels to %s (%s)", len(cal), p, name)
    return p
