"""``calibrate report --store FILE [--result DIR] [--validation DIR] -o DIR``."""

from __future__ import annotations

import argparse

from calibrate.cli import add_json, emit


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``calibrate report``."""
    p = sub.add_parser(
        "report",
        parents=[common],
        help="write a self-contained HTML report with PNG figures",
        description="Write report.html (figures embedded) and the PNG figures: design "
        "projections, measured vs predicted with the LOO error, response slices "
        "through the optimum, Pareto fronts, maps as heatmaps and surfaces, and "
        "the drive-cycle validation.",
    )
    p.add_argument("--store", required=True, metavar="FILE", help="bench store (SQLite)")
    p.add_argument(
        "--result", default=None, metavar="DIR", help="result directory of 'calibrate optimise'"
    )
    p.add_argument(
        "--validation",
        default=None,
        metavar="DIR",
        help="directory written by 'calibrate validate -o'",
    )
    p.add_argument("-o", "--output", required=True, metavar="DIR", help="report directory")
    add_json(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handle ``calibrate report``."""
    from calibrate import pipeline
    from calibrate.rundir import RunDir

    rundir = RunDir.of(
        store=args.store, result=args.result, validation=args.validation, report=args.output
    )
    info = pipeline.report(rundir)
    emit(
        args,
        info,
        f"wrote {info['path']} ({len(info['figures'])} figures: "
        f"{', '.join(info['sections']) or 'campaign only'})",
    )
    return 0
