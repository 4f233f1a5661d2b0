"""``calibrate plant a2l``: write the A2L description of the plant's ECU (XCP on Ethernet)."""

from __future__ import annotations

import argparse

from calibrate.cli import add_json, emit


def register(psub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``calibrate plant a2l``."""
    p = psub.add_parser(
        "a2l",
        parents=[common],
        help="write the ECU's A2L file (labels, signals, XCP on Ethernet)",
        description="Write the ASAP2 1.7 description of the plant's ECU: every calibration "
        "label as CHARACTERISTIC at its address in the ECU memory image, every signal as "
        "MEASUREMENT, and the IF_DATA of the XCP slave ('calibrate plant serve --xcp').",
    )
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="A2L file to write")
    p.add_argument("--model", default="pc-2.0", help="plant model preset (default pc-2.0)")
    p.add_argument(
        "--cal",
        default=None,
        metavar="FILE",
        help="calibration file the ECU will run (its axis sizes fix the addresses)",
    )
    p.add_argument(
        "--xcp",
        default="127.0.0.1:5555",
        metavar="HOST:PORT",
        help="XCP address written into the file (default 127.0.0.1:5555)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="replace an existing -o file hil-calibrate did not write (moved aside to "
        "FILE.old-DATE)",
    )
    add_json(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handler of ``calibrate plant a2l``."""
    from calibrate.outputs import guard_file
    from plant.ecu.a2l import a2l_name, dump_file
    from plant.ecu.ecu import baseline_calibration
    from plant.link.transport_udp import parse_hostport

    host, port = parse_hostport(args.xcp)
    guard_file(args.output, force=args.force, flag="-o")
    cal = baseline_calibration(args.model)
    if args.cal:
        from plant.ecu.formats import load_file
        from plant.ecu.labels import from_caldata

        cal = from_caldata(load_file(args.cal), base=cal, model=args.model)
    path = dump_file(args.output, cal, host=host, port=port)
    payload = {"path": str(path), "name": a2l_name(cal.model), "model": cal.model}
    emit(args, payload, f"wrote {path} ({a2l_name(cal.model)})")
    return 0
