"""The ``calibrate`` command line: one command, subcommands.

Each subcommand lives in its own module ``calibrate/cli/<name>_cmd.py`` exposing
``register(subparsers, common)``; this module discovers them, parses, and maps errors to exit
codes: 0 success, 2 bad input (one line naming what is wrong), 1 failure of the run. ``--debug``
shows tracebacks. Handlers only parse, resolve configuration once and call the library.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import importlib
import logging
import pkgutil
import signal
import sqlite3
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from calibrate.jsonio import dumps
from plant import __version__
from plant.errors import ConfigError, ToolkitError

log = logging.getLogger(__name__)

#: Order in which subcommands are listed by ``calibrate --help`` (the Z-process order).
ORDER = ("plant", "plan", "bench", "fit", "optimise", "export", "validate", "report", "run", "demo")


def _command_modules() -> list[str]:
    import calibrate.cli as pkg

    names = [m.name for m in pkgutil.iter_modules(pkg.__path__) if m.name.endswith("_cmd")]
    rank = {f"{n}_cmd": i for i, n in enumerate(ORDER)}
    return sorted(names, key=lambda n: (rank.get(n, len(rank)), n))


#: Subcommands a module adds besides the one named after it (for the stand-in of a module
#: that cannot be imported).
EXTRA_COMMANDS = {"run_cmd": ("demo",)}


def _import_command(module: str) -> Any:
    return importlib.import_module(f"calibrate.cli.{module}")


class CommandUnavailable(ToolkitError):
    """A subcommand whose module failed to import or register (the other commands work)."""


def _unavailable(module: str, exc: BaseException) -> Any:
    reason = f"{type(exc).__name__}: {exc}"

    def handler(args: argparse.Namespace) -> int:
        if getattr(args, "debug", False):
            raise exc
        raise CommandUnavailable(
            f"this command is unavailable: calibrate.cli.{module} failed to load ({reason}); "
            "the other commands work (rerun with --debug for the traceback)"
        )

    return handler, reason


def _register_module(
    module: str, sub: argparse._SubParsersAction, common: argparse.ArgumentParser
) -> None:
    """Import and register one command module; on any failure register stand-ins that report
    the failure when (and only when) that command is used."""
    try:
        _import_command(module).register(sub, common)
        return
    except Exception as exc:  # any failure of one module stays in that module
        handler, reason = _unavailable(module, exc)
        log.debug("command module %s failed to load", module, exc_info=True)
    for name in (module.removesuffix("_cmd"), *EXTRA_COMMANDS.get(module, ())):
        if name in sub.choices:  # partly registered before it failed
            sub.choices[name].set_defaults(func=handler, unavailable_command=True)
            continue
        p = sub.add_parser(name, parents=[common], help=f"(unavailable: {reason})", add_help=False)
        p.set_defaults(func=handler, unavailable_command=True)


def build_parser() -> argparse.ArgumentParser:
    """Build the full argument parser (every discovered subcommand).

    A command module that fails to import or register does not take the CLI down: its
    commands are listed as unavailable and report the failure when used (exit 1).
    """
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--debug",
        action="store_true",
        default=argparse.SUPPRESS,
        help="show tracebacks and debug logging",
    )
    common.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        default=argparse.SUPPRESS,
        help="informational logging on stderr",
    )
    parser = argparse.ArgumentParser(
        prog="calibrate",
        description="Model-based engine calibration on a HIL plant (DoE Z-process).",
        parents=[common],
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in _command_modules():
        _register_module(name, sub, common)
    return parser


@contextlib.contextmanager
def flag_names(**flags: str) -> Iterator[None]:
    """Name the command-line flag in a library error about an argument.

    Library functions speak of their arguments (``ConfigError(..., key="fmt")``); inside
    ``with flag_names(fmt="--format"):`` such an error reaches the user as ``--format: ...``.
    """
    try:
        yield
    except ConfigError as exc:
        flag = flags.get(exc.key or "")
        if flag is None:
            raise
        raise ConfigError(f"{flag}: {exc}", key=flag) from None


def add_json(parser: argparse.ArgumentParser) -> None:
    """Add the standard ``--json`` flag (one JSON object on stdout)."""
    parser.add_argument(
        "--json", action="store_true", help="print one JSON object on stdout instead of a table"
    )


def emit(args: argparse.Namespace, payload: dict[str, Any], text: str) -> None:
    """Print ``payload`` as JSON when ``--json`` was given, else ``text``."""
    if getattr(args, "json", False):
        sys.stdout.write(dumps(payload) + "\n")
    else:
        sys.stdout.write(text.rstrip("\n") + "\n")
    sys.stdout.flush()


#: Problems listed under an error (the rest are counted), and the longest line printed.
MAX_PROBLEMS = 20
MAX_LINE = 2000
#: errno values that mean the user named an unusable path (exit 2, not 1).
_INPUT_ERRNOS = {
    errno.ENOENT,
    errno.EISDIR,
    errno.ENOTDIR,
    errno.EEXIST,
    errno.EACCES,
    errno.EPERM,
    errno.EROFS,
    errno.ENAMETOOLONG,
    errno.ELOOP,
}


def int_at_least(low: int) -> Callable[[str], int]:
    """An argparse ``type``: an integer ``>= low`` (a clear usage error otherwise)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be at least {low}, got {value}")
        return value

    parse.__name__ = f"integer >= {low}"
    return parse


class Terminated(BaseException):
    """SIGTERM as an exception, so every writer's clean-up (temp files, child processes) runs."""


@contextlib.contextmanager
def _sigterm_raises() -> Iterator[None]:
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: object) -> None:
        raise Terminated()

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _clip(text: str) -> str:
    text = str(text)
    return text if len(text) <= MAX_LINE else text[:MAX_LINE] + f"... ({len(text)} characters)"


def _report(command: str, exc: BaseException, label: str = "error") -> None:
    sys.stderr.write(f"calibrate {command}: {label}: {_clip(str(exc))}\n")
    problems = getattr(exc, "problems", None)
    if problems and len(problems) > 1:
        for p in problems[:MAX_PROBLEMS]:
            sys.stderr.write(f"  - {_clip(p)}\n")
        if len(problems) > MAX_PROBLEMS:
            sys.stderr.write(f"  ... and {len(problems) - MAX_PROBLEMS} more problems\n")


def _os_error(exc: OSError) -> str:
    if exc.filename is not None and exc.strerror:
        return f"{exc.strerror}: {str(exc.filename)!r}"
    return str(exc)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``calibrate`` console script; returns the exit code."""
    parser = build_parser()
    # an unavailable command takes any arguments (it reports its failure, not a usage error)
    args, extra = parser.parse_known_args(argv)
    if extra and not getattr(args, "unavailable_command", False):
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    debug = getattr(args, "debug", False)
    level = (
        logging.DEBUG
        if debug
        else (logging.INFO if getattr(args, "verbose", False) else logging.WARNING)
    )
    logging.basicConfig(
        level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr
    )
    try:
        with _sigterm_raises():
            rc = args.func(args)
        return int(rc or 0)
    except KeyboardInterrupt:
        sys.stderr.write("calibrate: interrupted\n")
        return 130
    except Terminated:
        sys.stderr.write(f"calibrate {args.command}: terminated (SIGTERM)\n")
        return 143
    except ToolkitError as exc:
        if debug:
            raise
        _report(args.command, exc)
        return 2 if isinstance(exc, ValueError) else 1
    except OSError as exc:
        if debug:
            raise
        sys.stderr.write(f"calibrate {args.command}: error: {_clip(_os_error(exc))}\n")
        return 2 if exc.errno in _INPUT_ERRNOS or exc.errno is None else 1
    except sqlite3.Error as exc:
        if debug:
            raise
        msg = str(exc)
        hint = (
            " (another process is writing the store; wait for it to finish)"
            if "locked" in msg
            else ""
        )
        sys.stderr.write(f"calibrate {args.command}: error: store: {_clip(msg)}{hint}\n")
        return 2 if "not a database" in msg or "locked" in msg else 1
    except MemoryError:
        if debug:
            raise
        sys.stderr.write(
            f"calibrate {args.command}: error: out of memory: the input asks for more than "
            "this machine holds (e.g. [design] points or candidates)\n"
        )
        return 2
    except Exception as exc:
        if debug:
            raise
        sys.stderr.write(
            f"calibrate {args.command}: internal error: {type(exc).__name__}: {_clip(str(exc))} "
            "(rerun with --debug for the traceback)\n"
        )
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
