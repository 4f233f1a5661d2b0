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
from plant.errors import ConfigError, FormatError, UnknownNameError
from plant.fileio import atomic_write_bytes

log = logging.getLogger(__name__)

__all__ = [
    "FORMATS",
    "Codec",
    "FormatError",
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


def loads(text: str | bytes, fmt: str, source: str | None = None) -> CalibrationData:
    """Parse calibration data in format ``fmt`` (``source`` names the file in errors)."""
    c = codec(fmt)
    if isinstance(text, bytes) and c.NAME != "cdfx":
        text = _decode(text, source)
    return c.loads(text, source=source)  # type: ignore[arg-type]


def load(fp: IO[str] | IO[bytes], fmt: str, source: str | None = None) -> CalibrationData:
    """Read calibration data from an open file."""
    return loads(fp.read(), fmt, source=source or getattr(fp, "name", None))


def dump(cal: CalibrationData, fp: IO[str], fmt: str) -> None:
    """Write calibration data to an open text file."""
    fp.write(dumps(cal, fmt))


def _decode(data: bytes, source: str | None) -> str:
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        log.warning("%s is not UTF-8; reading it as Latin-1", source or "calibration data")
        return data.decode("latin-1")


def load_file(path: str | os.PathLike[str], fmt: str | None = None) -> CalibrationData:
    """Read a calibration file; the format is taken from the suffix unless ``fmt`` is given.

    Raises
    ------
    FileNotFoundError
        No such file.
    UnknownNameError
        Unknown format or suffix.
    FormatError
        Malformed content (with the line or element path).
    """
    p = Path(path)
    name = fmt or format_for_path(p)
    codec(name)  # validate the name before touching the file
    data = p.read_bytes()
    return loads(data, name, source=str(p))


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
