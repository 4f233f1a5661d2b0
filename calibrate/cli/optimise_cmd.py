"""``calibrate optimise --store FILE CAMPAIGN.toml [-o result/] [--json]``.

Fits the models (or loads them with ``--models-dir``), optimises the campaign's weighted
cycle (``[optimisation]``: objective, per-point limits, weighted budgets, margin, smoothness),
traces a fuel vs NOx Pareto front per operating point and fills the ``[maps]``. Writes the
result directory (layout and ``result.json`` schema: :mod:`calibrate.rundir`) via a temporary
directory renamed into place: ``result.json``, ``calibration.json`` (the filled maps),
``pareto.csv`` and ``models/``. The work is done by :func:`calibrate.pipeline.optimise`.
"""

from __future__ import annotations

import argparse

from calibrate.cli import add_json, emit, flag_names, int_at_least


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``calibrate optimise``."""
    p = sub.add_parser(
        "optimise",
        parents=[common],
        help="optimise settings and fill the ECU maps",
        description="Optimise the weighted cycle on the fitted models (budgets, limits, "
        "smoothness), trace Pareto fronts and fill the ECU maps.",
    )
    p.add_argument("--store", required=True, metavar="FILE", help="measurement store (SQLite)")
    p.add_argument("campaign", metavar="CAMPAIGN.toml", help="campaign file")
    p.add_argument(
        "-o",
        "--output",
        metavar="DIR",
        default="result",
        help="result directory (default: ./result)",
    )
    p.add_argument(
        "--models-dir",
        metavar="DIR",
        help="use models saved by 'calibrate fit' instead of fitting again",
    )
    p.add_argument("--no-pareto", action="store_true", help="skip the Pareto fronts")
    p.add_argument(
        "--force",
        action="store_true",
        help="replace a -o directory that hil-calibrate did not write (the old one is moved "
        "aside to NAME.old-DATE); default: refuse",
    )
    p.add_argument(
        "--validate",
        type=int_at_least(0),
        default=0,
        metavar="N",
        help="up to N validation rounds on the bench: measure the optimum, add it, refit, "
        "back off a measured miss (default 0)",
    )
    p.add_argument(
        "--plant",
        default=None,
        metavar="ADDRESS",
        help="plant for --validate (default: the campaign's [plant] address)",
    )
    add_json(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handler of ``calibrate optimise``."""
    from calibrate import pipeline
    from calibrate.cli.text import optimise_text
    from calibrate.rundir import RunDir

    camp = pipeline.load_campaign(args.campaign)
    rundir = RunDir.of(
        store=args.store, models=args.models_dir, result=args.output, force=args.force
    )
    with flag_names(result="-o", models="--models-dir", campaign="CAMPAIGN.toml"):
        res = pipeline.optimise(
            camp, rundir, pareto=not args.no_pareto, validate=args.validate, address=args.plant
        )
    payload = res.as_dict()
    emit(args, payload, optimise_text(payload))
    return 0
