"""``calibrate plant list``: the plant family (:mod:`plant.family`) with each plant's signals
(:func:`plant.listing.listing`; the same as ``python -m plant list``)."""

from __future__ import annotations

import argparse

from calibrate.cli import add_json, emit


def register(psub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``calibrate plant list``."""
    from plant.listing import add_arguments

    p = psub.add_parser(
        "list",
        parents=[common],
        help="the plant family: every registered plant with its signals",
        description="List the registered plants (the --model names), their rates and their "
        "signals (inputs, outputs, parameters with unit and range).",
    )
    add_arguments(p)
    add_json(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handler of ``calibrate plant list``."""
    from plant.listing import listing

    payload, text = listing(args.names, brief=args.brief)
    emit(args, payload, text)
    return 0
