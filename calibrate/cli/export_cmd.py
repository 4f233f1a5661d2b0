"""``calibrate export RESULT --format dcm|cdfx|csv|json -o FILE``: write the calibration.

``RESULT`` is an optimisation result directory written by ``calibrate optimise`` (it holds
``calibration.json``, a :class:`~plant.ecu.caldata.CalibrationData` in the JSON calibration
format, and ``result.json`` with at least ``campaign`` and ``campaign_hash``), or a calibration
file of any supported format (converted as it is). The output is written atomically; the
provenance (tool version, campaign, campaign hash, model hash) is recorded in the file. The
work is done by :mod:`calibrate.exporting`.
"""

from __future__ import annotations

import argparse

from calibrate.cli import add_json, emit, flag_names


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``calibrate export``."""
    from plant.ecu.formats import FORMATS

    p = sub.add_parser(
        "export",
        parents=[common],
        help="export an optimised calibration as DCM, CDFX, CSV or JSON",
        description="Convert an optimisation result directory (calibration.json + "
        "result.json, from 'calibrate optimise') or a calibration file into a "
        "calibration file for INCA / CANape / Vision or the plant ECU. Written "
        "atomically, with provenance (tool, campaign, campaign and model hash).",
    )
    p.add_argument(
        "result",
        metavar="RESULT",
        help="optimisation result directory, or a calibration file (.dcm, .cdfx, .csv, .json)",
    )
    p.add_argument(
        "--format",
        "-f",
        dest="fmt",
        choices=sorted(FORMATS),
        default=None,
        help="output format (default: from the suffix of -o)",
    )
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="file to write")
    p.add_argument(
        "--campaign",
        default=None,
        metavar="CAMPAIGN.toml",
        help="refuse a result directory that belongs to another campaign",
    )
    p.add_argument(
        "--skip-unsupported",
        action="store_true",
        help="DCM/CDFX input: read every label that can be read and list the skipped ones "
        "(line and reason); without it such labels refuse the file",
    )
    p.add_argument(
        "--encoding",
        default=None,
        metavar="NAME",
        help="text encoding of a DCM/CSV/JSON input (utf-8, latin-1, gbk ...; default: detected)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="replace an existing -o file that hil-calibrate did not write (it is moved aside "
        "to FILE.old-DATE)",
    )
    add_json(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handle ``calibrate export``."""
    from calibrate.cli.text import export_text
    from calibrate.exporting import export
    from calibrate.outputs import guard_file

    guard_file(args.output, force=args.force, flag="-o")
    opts = {"skip_unsupported": args.skip_unsupported, "encoding": args.encoding}
    with flag_names(fmt="--format", output="-o"):
        res = export(args.result, args.output, args.fmt, campaign=args.campaign, read_options=opts)
    skipped = "".join(f"\nskipped {s}" for s in res.skipped)
    emit(args, res.as_dict(), export_text(res) + skipped)
    return 0
