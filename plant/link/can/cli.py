"""``python -m plant.link.can``: write or check the DBC file of the car diesel or of any plant
of the family (``--model NAME``)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from plant.errors import ToolkitError
from plant.family import get_plant, plant_entry
from plant.fileio import atomic_write_text
from plant.link.can import family
from plant.link.can.dbc import dbc_string
from plant.link.can.layout import layout


def main(argv: Sequence[str] | None = None) -> int:
    """Write or check a DBC file (the car diesel's, or ``--model NAME``'s); the exit code."""
    parser = argparse.ArgumentParser(
        prog="python -m plant.link.can", description="Generate or check the plant's DBC file."
    )
    parser.add_argument(
        "--model",
        default=None,
        help="a plant of the family (python -m plant list); default the car diesel's database",
    )
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--write-dbc", metavar="PATH", help="write the DBC file")
    group.add_argument(
        "--check-dbc", metavar="PATH", help="exit 1 when PATH differs from the generated DBC"
    )
    args = parser.parse_args(argv)
    text, n = dbc_string(), len(layout())
    if args.model is not None:
        try:
            if plant_entry(args.model).family != "car-diesel":
                plant = get_plant(args.model)
                text, n = family.plant_dbc(plant), len(family.plant_layout(plant))
        except ToolkitError as exc:
            sys.stderr.write(f"python -m plant.link.can: error: {exc}\n")
            return 2
    model = f"--model {args.model} " if args.model else ""
    if args.write_dbc:
        path = atomic_write_text(Path(args.write_dbc), text)
        sys.stdout.write(f"wrote {path} ({n} messages)\n")
        return 0
    current = Path(args.check_dbc).read_bytes().decode("utf-8")
    if current != text:
        sys.stderr.write(
            f"{args.check_dbc} is out of date; regenerate with "
            f"python -m plant.link.can {model}--write-dbc {args.check_dbc}\n"
        )
        return 1
    sys.stdout.write(f"{args.check_dbc} is current\n")
    return 0
