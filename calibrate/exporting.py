"""Exporting an optimisation result: load its calibration and write it as DCM, CDFX, CSV, JSON.

An optimisation result directory (written by ``calibrate optimise``) holds
``calibration.json`` (a :class:`~plant.ecu.caldata.CalibrationData` in the JSON calibration
format), ``result.json`` (at least ``campaign`` and ``campaign_hash``) and usually ``models/``
(the fitted models, hashed into the provenance as ``model_hash``). :func:`load_result`
reads one (or any calibration file), checks that it belongs together and to the expected
campaign, and completes the provenance; :func:`export` writes it atomically in a format.
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

from calibrate.rundir import CALIBRATION_FILE, MODELS_DIR, RESULT_FILE, read_result_doc
from plant.errors import ConfigError, FormatError

if TYPE_CHECKING:  # pragma: no cover
    from calibrate.campaign import Campaign
    from plant.ecu.caldata import CalibrationData

log = logging.getLogger(__name__)

__all__ = [
    "CALIBRATION_FILE",
    "MODELS_DIR",
    "RESULT_FILE",
    "ExportResult",
    "LoadedResult",
    "export",
    "load_result",
    "models_hash",
]

#: result.json keys copied into the provenance when present.
_PROVENANCE_KEYS = ("campaign", "campaign_hash", "model_hash", "store_hash", "seed")


class LoadedResult(NamedTuple):
    """What :func:`load_result` read (unpacks as ``calibration, meta``)."""

    calibration: CalibrationData
    """The calibration, its provenance completed from ``result.json``."""
    meta: dict[str, Any]
    """``result.json``'s content (empty for a plain calibration file)."""


def load_result(
    result: str | Path,
    *,
    campaign: Campaign | str | Path | None = None,
    read_options: dict[str, Any] | None = None,
) -> LoadedResult:
    """Load the calibration of an optimisation result directory or a calibration file.

    Parameters
    ----------
    result : path
        Result directory (``calibration.json`` + ``result.json``) or calibration file.
    campaign : Campaign or path, optional
        Campaign (or campaign file) the result must belong to (name and SHA-256 of the
        campaign file are compared).
    read_options : dict, optional
        For a calibration file: ``skip_unsupported`` / ``encoding`` of
        :func:`plant.ecu.formats.load_file`.

    Returns
    -------
    LoadedResult
        The calibration (provenance completed from ``result.json``) and ``result.json``'s
        content (empty for a plain calibration file).

    Raises
    ------
    FileNotFoundError
        ``result`` does not exist.
    ConfigError
        A directory that is not a result directory, or one of another campaign.
    FormatError
        Malformed files.
    """
    from plant import __version__
    from plant.ecu.formats import load_file

    path = Path(result)
    if not path.exists():
        raise FileNotFoundError(f"result {str(path)!r} does not exist")
    meta: dict[str, Any] = {}
    if path.is_dir():
        cal_path, res_path = path / CALIBRATION_FILE, path / RESULT_FILE
        absent = [p.name for p in (cal_path, res_path) if not p.is_file()]
        if absent:
            raise ConfigError(
                f"{str(path)!r} is not an optimisation result directory (no "
                f"{' or '.join(absent)}; 'calibrate optimise' writes them)",
                key="RESULT",
            )
        meta = read_result_doc(res_path)
        cal = load_file(cal_path, "json")
        prov = cal.provenance
        for key in ("campaign", "campaign_hash"):
            if key in prov and prov[key] != meta[key]:
                raise ConfigError(
                    f"{str(path)!r}: {CALIBRATION_FILE} is from {key} {prov[key]!r} but "
                    f"{RESULT_FILE} says {meta[key]!r} (mixed result directory)",
                    key=key,
                )
        if campaign is not None:
            camp = _campaign(campaign)
            want = {"campaign": camp.campaign.name, "campaign_hash": camp.source_hash}
            for key, val in want.items():
                if meta[key] != val:
                    raise ConfigError(
                        f"{str(path)!r} belongs to another campaign: its {key} is "
                        f"{meta[key]!r}, {_where(camp, campaign)!r} has {val!r}",
                        key=key,
                    )
        for key in _PROVENANCE_KEYS:
            if key in meta and key not in prov and meta[key] is not None:
                cal.set_provenance(key, str(meta[key]))
        if "model_hash" not in prov and (path / MODELS_DIR).is_dir():
            cal.set_provenance("model_hash", models_hash(path / MODELS_DIR))
    else:
        if campaign is not None:
            log.warning(
                "the campaign is checked only for result directories, not for the "
                "calibration file %s",
                path,
            )
        cal = load_file(path, **(read_options or {}))
    cal.provenance.setdefault("tool", f"hil-calibrate {__version__}")
    if not cal.provenance.get("date"):  # the CDFX change history's DATE: the export time
        cal.set_provenance("date", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    cal.set_provenance("exported_by", f"hil-calibrate {__version__}")
    return LoadedResult(cal, meta)


def _campaign(campaign: Campaign | str | os.PathLike[str]) -> Campaign:
    from calibrate.campaign import Campaign, load_file

    return campaign if isinstance(campaign, Campaign) else load_file(campaign)


def _where(camp: Campaign, given: object) -> str:
    """How to name the campaign in a message: its file, else its name."""
    if not hasattr(given, "campaign"):
        return str(given)
    return camp.source_path or camp.campaign.name


def models_hash(directory: str | os.PathLike[str]) -> str:
    """SHA-256 over the files of a saved-models directory (relative paths and contents).

    The same models give the same hash wherever the directory is.
    """
    root = Path(directory)
    h = hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = f.relative_to(root).as_posix().encode("utf-8")
        h.update(len(rel).to_bytes(4, "big") + rel)
        data = f.read_bytes()
        h.update(len(data).to_bytes(8, "big") + data)
    return h.hexdigest()


@dataclass
class ExportResult:
    """What :func:`export` wrote."""

    path: Path
    format: str
    labels: int
    kinds: dict[str, int]
    provenance: dict[str, str] = field(default_factory=dict)
    #: Labels of the input skipped on request (``skip_unsupported``): name, line, reason.
    skipped: list[Any] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """The ``calibrate export --json`` object."""
        return {
            "path": str(self.path),
            "format": self.format,
            "labels": self.labels,
            "kinds": self.kinds,
            "campaign": self.provenance.get("campaign"),
            "provenance": self.provenance,
            "skipped": [
                {"label": s.name, "line": s.line, "element": s.element, "reason": s.reason}
                for s in self.skipped
            ],
        }


def export(
    result: str | os.PathLike[str],
    output: str | os.PathLike[str],
    fmt: str | None = None,
    *,
    campaign: Campaign | str | os.PathLike[str] | None = None,
    read_options: dict[str, Any] | None = None,
) -> ExportResult:
    """Write the calibration of ``result`` to ``output`` (atomically).

    Parameters
    ----------
    result : path
        Result directory or calibration file (see :func:`load_result`).
    output : path
        File to write.
    fmt : str, optional
        Format name; default from the suffix of ``output``. When both are given they must
        agree.
    campaign : path, optional
        Campaign file the result must belong to.
    read_options : dict, optional
        How to read a calibration file (``skip_unsupported``, ``encoding``).

    Raises
    ------
    ConfigError
        Format and suffix disagree, ``output`` is a directory, the result is foreign.
    FormatError
        Malformed input, a calibration without labels, or a label the format cannot carry
        (named with its kind).
    """
    from plant.ecu.formats import dump_file, format_for_path

    out = Path(output)
    if fmt is None:
        fmt = format_for_path(out)
    else:
        try:
            implied = format_for_path(out)
        except ConfigError:
            implied = fmt
        if implied != fmt:
            raise ConfigError(
                f"format {fmt!r} does not match the output file {str(out)!r} (its suffix is "
                f"that of {implied})",
                key="fmt",
            )
    if out.is_dir():
        raise ConfigError(f"output {str(out)!r} is a directory; give a file name", key="output")
    from calibrate.outputs import sweep_stale

    cal = load_result(result, campaign=campaign, read_options=read_options).calibration
    if len(cal) == 0:
        raise FormatError(
            "the calibration holds no labels; nothing to export", path=str(Path(result))
        )
    sweep_stale(out)
    dump_file(cal, out, fmt)
    return ExportResult(out, fmt, len(cal), cal.kinds(), dict(cal.provenance), cal.skipped)
