"""The plant family as a listing: every registered plant with its rates and signals (the body
of ``python -m plant list`` and of the calibration CLI's plant list)."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

from plant.family import get_plant, list_plants, plant_entry


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The list options (everything but ``--json``)."""
    p.add_argument(
        "names", nargs="*", metavar="NAME", help="only these plants (default: every plant)"
    )
    p.add_argument(
        "--brief", action="store_true", help="names and descriptions only (builds no plant)"
    )


def _signal_lines(desc: dict) -> list[str]:
    lines = []
    for causality in ("input", "output", "parameter"):
        sigs = [s for s in desc["signals"] if s["causality"] == causality]
        lines.append(f"  {causality}s ({len(sigs)}):")
        width = max((len(s["name"]) for s in sigs), default=0)
        for s in sigs:
            rng = f"{s['min']:g} .. {s['max']:g}"
            if s.get("values"):
                rng = " | ".join(s["values"])
            lines.append(f"    {s['name']:<{width}}  {s['unit']:<6} {rng:<20} {s['description']}")
    return lines


def listing(names: Sequence[str] = (), *, brief: bool = False) -> tuple[dict[str, Any], str]:
    """``({"plants": [...]}, text)`` for the plants ``names`` (default every plant).

    ``brief`` builds no plant (names, families and descriptions only).

    Raises
    ------
    UnknownNameError
        A name that is not registered (the message lists the family).
    """
    entries = [plant_entry(n) for n in (list(names) or list(list_plants()))]
    plants = []
    lines = []
    for e in entries:
        item: dict[str, Any] = {"name": e.name, "family": e.family, "description": e.description}
        lines.append(f"{e.name}  [{e.family}]  {e.description}")
        if not brief:
            plant = get_plant(e.name)
            try:
                desc = plant.describe()
            finally:
                plant.close()
            item.update(
                model_rate_hz=desc["model_rate_hz"],
                control_rate_hz=desc["control_rate_hz"],
                signals=desc["signals"],
            )
            lines.append(
                f"  model {desc['model_rate_hz']:g} Hz, control {desc['control_rate_hz']:g} Hz"
            )
            lines += _signal_lines(desc)
        plants.append(item)
    return {"plants": plants}, "\n".join(lines)
