"""``calibrate export RESULT --format dcm|cdfx|csv|json -o FILE``: write the calibration.

``RESULT`` is an optimisation result directory written by ``calibrate optimise`` (it holds
``calibration.json``, a :class:`~plant.ecu.caldata.CalibrationData` in the JSON calibration
format, and ``result.json`` with at least ``campaign`` and ``campaign_hash``), or a calibration
file of any supported format (converted as it is). The output is written atomically; the
provenance (tool version, campaign, campaign hash, model hash) is recorded in the file.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

from calibrate.cli import add_json, emit
from plant.errors import ConfigError, FormatError

log = logging.getLogger(__name__)

#: Files of an optimisation result directory.
CALIBRATION_FILE = "calibration.json"
RESULT_FILE = "result.json"
#: result.json keys copied into the provenance when present.
_PROVENANCE_KEYS = ("campaign", "campaign_hash", "model_hash", "store_hash", "seed")


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``calibrate export``."""
    from plant.ecu.formats import FORMATS

    p = sub.add_parser(
        "export", parents=[common],
        help="export an optimised calibration as DCM, CDFX, CSV or JSON",
        description="Convert an optimisation result directory (calibration.json + "
                    "result.json, from 'calibrate optimise') or a calibration file into a "
                    "calibration file for INCA / CANape / Vision or the plant ECU. Written "
                    "atomically, with provenance (tool, campaign, campaign and model hash).")
    p.add_argument("result", metavar="RESULT",
                   help="optimisation result directory, or a calibration file "
                        "(.dcm, .cdfx, .csv, .json)")
    p.add_argument("--format", "-f", dest="fmt", choices=sorted(FORMATS), default=None,
                   help="output format (default: from the suffix of -o)")
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="file to write")
    p.add_argument("--campaign", default=None, metavar="CAMPAIGN.toml",
                   help="refuse a result directory that belongs to another campaign")
    add_json(p)
    p.set_defaults(func=run)


def _read_result_json(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise FormatError(f"invalid JSON: {exc.msg}", path=str(path), line=exc.lineno) from None
    if not isinstance(doc, dict):
        raise FormatError("must be a JSON object", path=str(path))
    missing = [k for k in ("campaign", "campaign_hash") if not isinstance(doc.get(k), str)
               or not doc.get(k)]
    if missing:
        raise FormatError(f"not an optimisation result: missing {', '.join(missing)}",
                          path=str(path))
    return doc


def load_result(result: str | Path, *, campaign: str | Path | None = None) -> tuple[Any, dict]:
    """Load the calibration of an optimisation result directory or a calibration file.

    Parameters
    ----------
    result : path
        Result directory (``calibration.json`` + ``result.json``) or calibration file.
    campaign : path, optional
        Campaign file the result must belong to (name and SHA-256 of the file are compared).

    Returns
    -------
    (CalibrationData, dict)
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
            raise ConfigError(f"{str(path)!r} is not an optimisation result directory (no "
                              f"{' or '.join(absent)}; 'calibrate optimise' writes them)",
                              key="RESULT")
        meta = _read_result_json(res_path)
        cal = load_file(cal_path, "json")
        prov = cal.provenance
        for key in ("campaign", "campaign_hash"):
            if key in prov and prov[key] != meta[key]:
                raise ConfigError(
                    f"{str(path)!r}: {CALIBRATION_FILE} is from {key} {prov[key]!r} but "
                    f"{RESULT_FILE} says {meta[key]!r} (mixed result directory)", key=key)
        if campaign is not None:
            from calibrate.campaign import load_file as load_campaign

            camp = load_campaign(campaign)
            want = {"campaign": camp.campaign.name, "campaign_hash": camp.source_hash}
            for key, val in want.items():
                if meta[key] != val:
                    raise ConfigError(
                        f"{str(path)!r} belongs to another campaign: its {key} is "
                        f"{meta[key]!r}, {str(campaign)!r} has {val!r}", key=key)
        for key in _PROVENANCE_KEYS:
            if key in meta and key not in prov and meta[key] is not None:
                cal.set_provenance(key, str(meta[key]))
    else:
        if campaign is not None:
            log.warning("--campaign is checked only for result directories")
        cal = load_file(path)
    cal.provenance.setdefault("tool", f"hil-calibrate {__version__}")
    return cal, meta


def run(args: argparse.Namespace) -> int:
    """Handle ``calibrate export``."""
    from plant.ecu.formats import dump_file, format_for_path

    out = Path(args.output)
    fmt = args.fmt
    if fmt is None:
        fmt = format_for_path(out)
    else:
        try:
            implied = format_for_path(out)
        except ConfigError:
            implied = fmt
        if implied != fmt:
            raise ConfigError(f"--format {fmt} but the output file {str(out)!r} has the "
                              f"suffix of {implied}", key="--format")
    if out.is_dir():
        raise ConfigError(f"-o {str(out)!r} is a directory; give a file name", key="-o")
    cal, _meta = load_result(args.result, campaign=args.campaign)
    dump_file(cal, out, fmt)
    kinds = cal.kinds()
    payload = {"path": str(out), "format": fmt, "labels": len(cal), "kinds": kinds,
               "campaign": cal.provenance.get("campaign"),
               "provenance": dict(cal.provenance)}
    desc = ", ".join(f"{n} {k}{'s' if n != 1 else ''}" for k, n in kinds.items())
    emit(args, payload, f"wrote {out} ({fmt}, {len(cal)} labels: {desc or 'none'})")
    return 0
