"""``calibrate run CAMPAIGN.toml [-o DIR]`` and ``calibrate demo [DIR]``: the whole loop.

Plan, bench (embedded plant over UDP by default), fit, optimise, export, validate, report —
the stages of :mod:`calibrate.pipeline` (the very functions ``calibrate plan``, ``calibrate
bench run`` ... call), on the campaign loaded once. Every stage writes into DIR (layout:
:mod:`calibrate.rundir`); re-running the same command resumes: the plan is reused, the bench
store resumes where it stopped, and the later stages are redone from the store.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
from pathlib import Path
from typing import Any

from calibrate.cli import add_json, emit, int_at_least
from plant.errors import ConfigError

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``calibrate run`` and ``calibrate demo``."""
    p = sub.add_parser(
        "run",
        parents=[common],
        help="the whole loop: plan, bench, fit, optimise, export, validate, report",
        description="Run a campaign end to end into DIR: plan, bench (embedded plant over UDP "
        "by default), fit, optimise, export, validate, report. Resumable: re-run "
        "the same command after an interruption.",
    )
    p.add_argument(
        "campaign",
        metavar="CAMPAIGN.toml",
        help="campaign file, or a transient DoE study ([study]: the manoeuvre per point on "
        "the bench; calibrate/examples/transient/)",
    )
    p.add_argument(
        "-o",
        "--output",
        metavar="DIR",
        default=None,
        help="output directory (default: ./<campaign name>-run)",
    )
    _common_run_args(p)
    p.set_defaults(func=_run)

    d = sub.add_parser(
        "demo",
        parents=[common],
        help="write the shipped example campaign and run it",
        description="Copy the shipped reference campaign (8 operating points x 30 points, "
        "4 factors, pc-2.0 plant) into DIR and run the whole loop on it.",
    )
    d.add_argument(
        "directory",
        metavar="DIR",
        nargs="?",
        default="demo",
        help="where to write the campaign and the results (default: ./demo)",
    )
    d.add_argument(
        "--example",
        default="reference",
        help="shipped example campaign to run (default: reference)",
    )
    _common_run_args(d)
    d.set_defaults(func=_demo)


def _common_run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--plant",
        default=None,
        metavar="ADDRESS",
        help="plant address (default: the campaign's [plant] address)",
    )
    p.add_argument(
        "--limit-points",
        type=int_at_least(1),
        default=None,
        metavar="N",
        help="measure at most N points in this run (the rest stay pending)",
    )
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="bench progress bar on stderr (default: only on a terminal)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="run into a non-empty directory that holds no previous run, and move aside "
        "(to NAME.old-DATE) models / result directories hil-calibrate did not write",
    )
    from calibrate.cli.bench_cmd import add_cluster_args

    add_cluster_args(p)
    add_json(p)


def _stage_line(msg: str) -> None:
    sys.stderr.write(msg + "\n")
    sys.stderr.flush()


def _run_into(args: argparse.Namespace, campaign: Any, out: Path) -> dict[str, Any]:
    from calibrate import pipeline
    from calibrate.rundir import RunDir

    res = pipeline.run(
        campaign,
        RunDir.at(out, force=args.force),
        address=args.plant,
        limit_points=args.limit_points,
        progress=args.progress,
        workers=args.workers,
        scheduler=args.scheduler,
        on_stage=_stage_line,
    )
    return res.as_dict()


def _run(args: argparse.Namespace) -> int:
    from calibrate import pipeline
    from calibrate.cli.text import run_text
    from calibrate.outputs import safe_name
    from calibrate.transient_run import is_transient_file

    if is_transient_file(args.campaign):  # a transient DoE campaign ([study]): its own stages
        from calibrate.cli.transient_cmd import run_campaign

        return run_campaign(args)
    camp = pipeline.load_campaign(args.campaign)  # bad input stops here, before any write
    if args.output is not None:
        out = Path(args.output)
    else:  # under the working directory, whatever the campaign's name
        out = Path(f"{safe_name(camp.campaign.name)}-run")
    summary = _run_into(args, camp, out)
    emit(args, summary, run_text(summary))
    return 3 if summary.get("accepted") is False else 0


def _demo(args: argparse.Namespace) -> int:
    from calibrate import pipeline
    from calibrate.campaign import example_path
    from calibrate.cli.text import run_text

    src = example_path(args.example)
    if not args.example.replace("-", "").replace("_", "").isalnum() or not src.is_file():
        raise ConfigError(
            f"no shipped example campaign {args.example!r}; valid: "
            + ", ".join(sorted(p.stem for p in src.parent.glob("*.toml")))
        )
    d = Path(args.directory)
    d.mkdir(parents=True, exist_ok=True)
    target = d / src.name
    if not target.exists():
        shutil.copyfile(src, target)
    elif target.read_bytes() != src.read_bytes():
        log.warning("%s exists and differs from the shipped example; running it as it is", target)
    summary = _run_into(args, pipeline.load_campaign(target), d / "run")
    summary["campaign_file"] = str(target)
    emit(args, summary, run_text(summary))
    return 3 if summary.get("accepted") is False else 0
