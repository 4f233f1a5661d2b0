"""``calibrate plant serve``: the plant server of :mod:`plant.serve` (the same as
``python -m plant serve``; arguments identical)."""

from __future__ import annotations

import argparse

from calibrate.cli import add_json
from plant import serve


def register(psub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``calibrate plant serve``."""
    p = psub.add_parser(
        "serve",
        parents=[common],
        help="serve the plant over UDP/CAN (watchdog, pacing)",
        description=serve.DESCRIPTION,
    )
    serve.add_arguments(p)
    add_json(p)
    p.set_defaults(func=serve.run)


run = serve.run
