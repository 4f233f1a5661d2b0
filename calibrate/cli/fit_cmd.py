"""``calibrate fit --store FILE [CAMPAIGN.toml] [--models-dir DIR] [--json]``.

Fits one surrogate per response of the campaign's ``[responses]`` (``[model]`` settings: type
or automatic choice by cross-validated error, local or global scope), prints the quality
table (model chosen, RMSE, R^2, LOO RMSE, k-fold CV RMSE, outliers) and saves the models
(JSON + NPZ) to ``--models-dir`` (default: ``<store>_models`` next to the store). The work is
done by :func:`calibrate.pipeline.fit`.
"""

from __future__ import annotations

import argparse

from calibrate.cli import add_json, emit, flag_names


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``calibrate fit``."""
    p = sub.add_parser(
        "fit",
        parents=[common],
        help="fit surrogate models to a store's measurements",
        description="Fit a surrogate model per response to the measured points of a store "
        "and print the quality table. The campaign is read from the store unless "
        "CAMPAIGN.toml is given.",
    )
    p.add_argument("--store", required=True, metavar="FILE", help="measurement store (SQLite)")
    p.add_argument(
        "campaign",
        nargs="?",
        metavar="CAMPAIGN.toml",
        help="campaign file (default: the campaign kept in the store)",
    )
    p.add_argument(
        "--models-dir",
        metavar="DIR",
        help="where to save the models (default: <store>_models next to the store)",
    )
    p.add_argument("--no-kfold", action="store_true", help="skip the k-fold CV figure (faster)")
    p.add_argument(
        "--force",
        action="store_true",
        help="replace a --models-dir that hil-calibrate did not write (the old one is moved "
        "aside to NAME.old-DATE); default: refuse",
    )
    add_json(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handler of ``calibrate fit``."""
    from calibrate import pipeline
    from calibrate.cli.text import quality_text
    from calibrate.rundir import RunDir, default_models_dir

    camp = pipeline.load_campaign(args.campaign) if args.campaign else None
    models = args.models_dir or default_models_dir(args.store)
    rundir = RunDir.of(store=args.store, models=models, force=args.force)
    with flag_names(models="--models-dir", campaign="CAMPAIGN.toml"):
        res = pipeline.fit(camp, rundir, kfold=not args.no_kfold)
    payload = res.as_dict()
    emit(args, payload, quality_text(payload["responses"]) + f"\nmodels saved to {models}")
    return 0
