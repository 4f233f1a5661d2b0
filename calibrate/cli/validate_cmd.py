"""``calibrate validate --cal NEW [--baseline OLD] --cycle wltc3b|nedc [--json] [--plot DIR]
[-o DIR]``.

Drives the cycle with the new calibration and with the baseline (``--baseline`` file, or the
plant's shipped baseline calibration) and prints fuel, CO2, NOx, soot, the maximum exhaust
temperature and the limit exceedances of both side by side.
"""

from __future__ import annotations

import argparse

from calibrate.cli import add_json, emit, int_at_least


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
        "(default: the campaign's first [validate] cycle, else wltc3b)",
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
    p.add_argument("--seed", type=int_at_least(0), default=0, help="simulation seed (default 0)")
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


def run(args: argparse.Namespace) -> int:
    """Handle ``calibrate validate``."""
    from calibrate import pipeline
    from calibrate.rundir import RunDir

    camp = pipeline.load_campaign(args.campaign) if args.campaign is not None else None
    res = pipeline.validate(
        camp,
        RunDir.of(validation=args.output),
        calibration=args.cal,
        baseline=args.baseline,
        cycle=args.cycle,
        model=args.model,
        seed=args.seed,
        plot=args.plot,
    )
    text = res.report.table()
    if res.plots is not None:
        text += "\nplots: " + ", ".join(str(f) for f in res.plots)
    if res.saved is not None:
        text += "\nsaved: " + ", ".join(str(f) for f in res.saved)
    emit(args, res.as_dict(), text)
    return 0
