"""``calibrate plan CAMPAIGN.toml [-o plan.csv] [--json] [--plot design.png]``.

Makes the campaign's DoE plan, prints its quality metrics (per operating point and overall),
optionally writes ``plan.csv`` + ``plan.toml`` and a pair plot. With ``--check PLAN.csv`` it
validates an existing plan file against the campaign instead; with ``--augment PLAN.csv`` it
adds a stage of new points to an existing plan (staged DoE). The work is done by
:mod:`calibrate.pipeline`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from calibrate.cli import add_json, emit, int_at_least


def _ids(text: str) -> list[int]:
    from plant.errors import ConfigError

    try:
        return [int(x) for x in text.replace(" ", "").split(",") if x]
    except ValueError:
        raise ConfigError(
            f"--infeasible: expected comma-separated point ids, got {text!r}", key="--infeasible"
        ) from None


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``calibrate plan``."""
    p = sub.add_parser(
        "plan",
        parents=[common],
        help="make the campaign's DoE test plan",
        description="Make the DoE test plan of a campaign (factors, constraints, operating "
        "points, [design]) and print its quality metrics: D-efficiency and "
        "condition number for the design's model order, minimum pairwise "
        "distance (coded), centered L2 discrepancy, points per model parameter.",
    )
    p.add_argument("campaign", metavar="CAMPAIGN.toml", help="campaign file")
    p.add_argument(
        "-o",
        "--output",
        metavar="PLAN.csv",
        help="write the plan to PLAN.csv and its sidecar PLAN.toml",
    )
    p.add_argument("--plot", metavar="PNG", help="pair plot of the design (PNG)")
    p.add_argument(
        "--seed", type=int_at_least(0), default=None, help="override [campaign].seed for this plan"
    )
    p.add_argument(
        "--check",
        metavar="PLAN.csv",
        help="validate an existing plan file against the campaign instead",
    )
    p.add_argument(
        "--augment",
        metavar="PLAN.csv",
        help="staged DoE: add --new points to this existing plan (write with -o)",
    )
    p.add_argument(
        "--new",
        type=int_at_least(1),
        default=10,
        metavar="N",
        help="with --augment: new points per operating point (local plan) or in "
        "total (global plan); default 10",
    )
    p.add_argument(
        "--method",
        choices=("maximin", "d_optimal"),
        default="maximin",
        help="with --augment: maximise the minimum distance or D-optimality",
    )
    p.add_argument(
        "--infeasible",
        metavar="IDS",
        default="",
        help="with --augment: comma-separated point ids found infeasible",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="replace an existing -o file (or its .toml sidecar) that is not a plan (it is "
        "moved aside to NAME.old-DATE)",
    )
    add_json(p)
    p.set_defaults(func=run)


def _own_file(path: Path, first: bytes) -> bool:
    """Whether ``path`` is empty or starts (after blank lines and comments) like ``first``."""
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    lines = [ln.strip() for ln in head.splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith(b"#")]
    return not lines or lines[0].startswith(first)


def check_outputs(campaign: str, output: str, *, force: bool = False) -> None:
    """Refuse (exit 2) a plan output that would overwrite the campaign file itself, or a
    CSV / sidecar that is not a plan (unless ``force``: moved aside)."""
    from calibrate.outputs import aside
    from plant.errors import ConfigError

    out = Path(output)
    side = out.with_suffix(".toml")
    camp = Path(campaign).resolve()
    for p, what in ((out, "the plan"), (side, "the plan's sidecar")):
        if p.resolve() == camp:
            raise ConfigError(
                f"-o {output}: {what} {str(p)!r} would overwrite the campaign file itself; "
                "give the plan another name",
                key="-o",
            )
    for p, first in ((out, b"point_id,"), (side, b"[plan]")):
        if not p.is_file() or _own_file(p, first):
            continue  # absent, a directory (named by the pipeline), or a plan of ours
        if force:
            aside(p)
            continue
        raise ConfigError(
            f"-o {output}: {str(p)!r} exists and is not a plan file; refusing to replace it: "
            "choose another name, or --force to move it aside",
            key="-o",
        )


def run(args: argparse.Namespace) -> int:
    """Handler of ``calibrate plan``."""
    from calibrate import pipeline
    from calibrate.cli.text import plan_text
    from calibrate.rundir import RunDir

    camp = pipeline.with_seed(pipeline.load_campaign(args.campaign), args.seed)
    if args.check:
        chk = pipeline.check_plan_file(camp, args.check)
        text = (
            f"{args.check}: {len(chk.plan)} points match campaign "
            f"{camp.campaign.name!r} (factors, bounds, constraints)"
        )
        emit(args, chk.as_dict(), text)
        return 0
    if args.output:
        check_outputs(args.campaign, args.output, force=args.force)
    if args.plot:
        from calibrate.outputs import check_png

        check_png(args.plot, force=args.force)
    rundir = RunDir.of(plan=args.output)
    if args.augment:
        res = pipeline.augment_plan(
            camp,
            rundir,
            args.augment,
            new=args.new,
            method=args.method,
            infeasible=_ids(args.infeasible),
            plot=args.plot,
        )
    else:
        res = pipeline.plan(camp, rundir, plot=args.plot)
    emit(args, res.as_dict(), plan_text(res))
    return 0
