"""``calibrate plant list``: the plant family (:mod:`plant.family`) with each plant's signals."""

from __future__ import annotations

import argparse

from calibrate.cli import add_json, emit


def register(psub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``calibrate plant list``."""
    p = psub.add_parser(
        "list",
        parents=[common],
        help="the plant family: every registered plant with its signals",
        description="List the registered plants (the --model names), their rates and their "
        "signals (inputs, outputs, parameters with unit and range).",
    )
    p.add_argument(
        "names", nargs="*", metavar="NAME", help="only these plants (default: every plant)"
    )
    p.add_argument(
        "--brief", action="store_true", help="names and descriptions only (builds no plant)"
    )
    add_json(p)
    p.set_defaults(func=run)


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


def run(args: argparse.Namespace) -> int:
    """Handler of ``calibrate plant list``."""
    from plant.family import get_plant, list_plants, plant_entry

    names = list(args.names) or list(list_plants())
    entries = [plant_entry(n) for n in names]  # unknown names: exit 2 naming the family
    plants = []
    lines = []
    for e in entries:
        item = {"name": e.name, "family": e.family, "description": e.description}
        lines.append(f"{e.name}  [{e.family}]  {e.description}")
        if not args.brief:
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
    emit(args, {"plants": plants}, "\n".join(lines))
    return 0
