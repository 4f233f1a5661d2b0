"""``calibrate validate --cal NEW [--baseline OLD] --cycle wltc3b|nedc [--json] [--plot DIR]
[-o DIR]``.

Drives the cycle with the new calibration and with the baseline (``--baseline`` file, or the
plant's shipped baseline calibration) and prints fuel, CO2, NOx, soot, the maximum exhaust
temperature and the limit exceedances of both side by side.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from calibrate.cli import add_json, emit

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``calibrate validate``."""
    from calibrate.validation import CYCLES

    p = sub.add_parser(
        "validate",
        parents=[common],
        help="run a drive cycle with a new calibration and the baseline, compare them",
        description="Drive a cycle with the new calibration and with the baseline and "
        "compare fuel (L/100 km, CO2 g/km), NOx and soot (mg/km), exhaust "
        "temperature and the time spent beyond each plant / campaign limit.",
    )
    p.add_argument(
        "--cal",
        required=True,
        metavar="NEW",
        help="new calibration file (.dcm, .cdfx, .csv, .json), or a result "
        "directory of 'calibrate optimise'; labels it lacks come from the "
        "plant baseline",
    )
    p.add_argument(
        "--baseline",
        default=None,
        metavar="OLD",
        help="calibration to compare with (default: the campaign's [validate] "
        "baseline, else the plant's shipped baseline)",
    )
    p.add_argument(
        "--cycle",
        default=None,
        help=f"drive cycle: {', '.join(CYCLES)} or a CSV file (time_s,speed_kmh) "
        "(default: the campaign's [validate] cycle, else wltc3b)",
    )
    p.add_argument(
        "--model",
        default=None,
        help="engine preset (default: the campaign's plant model, else the "
        "calibration's 'model' provenance, else pc-2.0)",
    )
    p.add_argument(
        "--campaign",
        default=None,
        metavar="CAMPAIGN.toml",
        help="also check the campaign's [[limits]]",
    )
    p.add_argument("--seed", type=int, default=0, help="simulation seed (default 0)")
    p.add_argument(
        "--plot", default=None, metavar="DIR", help="write traces.png and summary.png into DIR"
    )
    p.add_argument(
        "-o",
        "--output",
        default=None,
        metavar="DIR",
        help="save validation.json and traces.csv.gz into DIR (for reports)",
    )
    add_json(p)
    p.set_defaults(func=run)


def _calibration_arg(value: str) -> object:
    """A calibration file, or the calibration.json of a result directory."""
    path = Path(value)
    if path.is_dir():
        from calibrate.exporting import load_result

        cal, _ = load_result(path)
        return cal
    if not path.exists():
        raise FileNotFoundError(f"calibration {value!r} does not exist")
    from plant.ecu.formats import load_file

    return load_file(path)


def run(args: argparse.Namespace) -> int:
    """Handle ``calibrate validate``."""
    from calibrate.validation import plot_traces, validate

    limits: list = []
    cycle, model, baseline = args.cycle, args.model, args.baseline
    if args.campaign is not None:
        from calibrate.campaign import load_file as load_campaign

        camp = load_campaign(args.campaign)
        limits = list(camp.limits)
        cycle = cycle or camp.validate_.cycle_list()[0]
        model = model or camp.plant.model
        if baseline is None and camp.validate_.baseline:
            # relative to the campaign file, like every path in it
            baseline = str(Path(args.campaign).parent / camp.validate_.baseline)
    new = _calibration_arg(args.cal)
    base = _calibration_arg(baseline) if baseline is not None else None
    if model is None:
        model = getattr(new, "provenance", {}).get("model", "pc-2.0")
    report = validate(
        new, baseline=base, cycle=cycle or "wltc3b", model=model, limits=limits, seed=args.seed
    )
    report.runs[0].source = args.cal
    if baseline is not None:
        report.runs[1].source = baseline
    payload = report.as_dict()
    text = report.table()
    if args.plot is not None:
        files = plot_traces(report, args.plot)
        payload["plots"] = [str(f) for f in files]
        text += "\nplots: " + ", ".join(str(f) for f in files)
    if args.output is not None:
        files = report.save(args.output)
        payload["saved"] = [str(f) for f in files]
        text += "\nsaved: " + ", ".join(str(f) for f in files)
    emit(args, payload, text)
    return 0
