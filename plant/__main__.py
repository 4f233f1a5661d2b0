"""``python -m plant``: the plant's own entry point (``python -m plant serve ...``,
``python -m plant list``).

The server of :mod:`plant.serve` (the calibration CLI's plant server wraps the same code with
identical arguments), so a rig can start a plant without the rest of the toolkit. Exit codes:
0 success, 2 bad input (one line naming what is wrong), 1 failure of the run; ``--debug``
shows tracebacks.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from plant import __version__
from plant.errors import ToolkitError


def build_parser() -> argparse.ArgumentParser:
    """``python -m plant`` with its subcommands."""
    from plant import serve

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks"
    )
    common.add_argument(
        "-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="info logging"
    )
    parser = argparse.ArgumentParser(
        prog="python -m plant", description="The HIL plant.", parents=[common]
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    p = sub.add_parser(
        "serve",
        parents=[common],
        help="serve the plant over UDP/CAN (watchdog, pacing)",
        description=serve.DESCRIPTION,
    )
    serve.add_arguments(p)
    p.add_argument(
        "--json", action="store_true", help="print one JSON object on stdout instead of a table"
    )
    p.set_defaults(func=serve.run)
    lp = sub.add_parser(
        "list",
        parents=[common],
        help="the plant family: every registered plant with its signals",
        description="List the registered plants (the --model names) with their signals.",
    )
    from plant import listing

    listing.add_arguments(lp)
    lp.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    lp.set_defaults(func=_run_list)
    return parser


def _run_list(args: argparse.Namespace) -> int:
    from plant import listing
    from plant.serve import emit

    payload, text = listing.listing(args.names, brief=args.brief)
    emit(args, payload, text)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Parse, run, map errors to exit codes."""
    args = build_parser().parse_args(argv)
    debug = getattr(args, "debug", False)
    level = logging.DEBUG if debug else (logging.INFO if getattr(args, "verbose", False) else 30)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        sys.stderr.write("plant: interrupted\n")
        return 130
    except ToolkitError as exc:
        if debug:
            raise
        sys.stderr.write(f"plant {args.command}: error: {exc}\n")
        return 2 if isinstance(exc, ValueError) else 1
    except (FileNotFoundError, IsADirectoryError, PermissionError) as exc:
        if debug:
            raise
        sys.stderr.write(f"plant {args.command}: error: {exc}\n")
        return 2
    except Exception as exc:
        if debug:
            raise
        sys.stderr.write(
            f"plant {args.command}: internal error: {type(exc).__name__}: {exc} "
            "(rerun with --debug for the traceback)\n"
        )
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
