"""``calibrate plant ...``: the plant group.

Its subcommands live in modules ``calibrate/cli/plant_<name>.py`` exposing
``register(plant_subparsers, common)``; they are discovered here so that the simulation
commands and the server commands are kept in separate rooms.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``calibrate plant`` and its subcommands."""
    import calibrate.cli as pkg

    parser = sub.add_parser(
        "plant",
        parents=[common],
        help="the HIL plant: serve, simulate a drive cycle, steady states",
        description="The diesel engine + driveline + ECU plant.",
    )
    psub = parser.add_subparsers(dest="plant_command", metavar="PLANT_COMMAND")
    psub.required = True
    names = sorted(
        m.name
        for m in pkgutil.iter_modules(pkg.__path__)
        if m.name.startswith("plant_") and m.name != "plant_cmd"
    )
    for name in names:
        importlib.import_module(f"calibrate.cli.{name}").register(psub, common)
