"""``calibrate bench run | status | export-mdf``: run a campaign's plan on the plant.

``run`` resolves everything once (campaign, plan, store, plant address), refuses a plan that
does not match the campaign before the plant is touched, starts the embedded plant server when
the address is ``embedded``, and calls :class:`bench.runner.CampaignRunner`.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from calibrate.cli import add_json, emit, int_at_least

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``calibrate bench`` and its subcommands."""
    parser = sub.add_parser(
        "bench",
        parents=[common],
        help="run a DoE plan on the plant (steady state, limits, crash-safe store)",
        description="Bench automation: run plans with steady-state gating and online limit "
        "search into a crash-safe store; status; MDF4 export.",
    )
    bsub = parser.add_subparsers(dest="bench_command", metavar="BENCH_COMMAND")
    bsub.required = True

    p = bsub.add_parser(
        "run",
        parents=[common],
        help="run (or resume) a campaign's plan",
        description="Run the plan of CAMPAIGN.toml on the plant; re-running "
        "the same command resumes.",
    )
    p.add_argument("campaign", metavar="CAMPAIGN.toml", help="campaign file")
    p.add_argument(
        "--plan",
        default=None,
        metavar="plan.csv",
        help="plan file (default: generated from the campaign)",
    )
    p.add_argument(
        "--store",
        default=None,
        metavar="FILE",
        help="store file (default: <campaign stem>.db in the current directory)",
    )
    p.add_argument(
        "--plant",
        default=None,
        metavar="ADDRESS",
        help="plant address: embedded | udp://host:port | can://iface/channel | "
        "inproc (default: the campaign's [plant] address)",
    )
    p.add_argument(
        "--limit-points",
        type=int_at_least(1),
        default=None,
        metavar="N",
        help="run at most N of the points still to run",
    )
    p.add_argument(
        "--force-new",
        action="store_true",
        help="replace an existing store of another campaign (kept as .bak)",
    )
    add_cluster_args(p)
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="progress bar on stderr (default: only on a terminal)",
    )
    add_json(p)
    p.set_defaults(func=_run)

    p = bsub.add_parser(
        "status",
        parents=[common],
        help="counts by status, last events",
        description="Show a store's progress: counts by status and the last limit events.",
    )
    p.add_argument("--store", required=True, metavar="FILE")
    p.add_argument(
        "--events", type=int_at_least(0), default=10, metavar="N", help="last N limit events"
    )
    add_json(p)
    p.set_defaults(func=_status)

    p = bsub.add_parser(
        "export-mdf",
        parents=[common],
        help="write the traces as MDF4",
        description="Write every point's trace from the store to an MDF4 file (asammdf).",
    )
    p.add_argument("--store", required=True, metavar="FILE")
    p.add_argument("-o", "--output", required=True, metavar="traces.mf4")
    p.add_argument(
        "--force",
        action="store_true",
        help="replace a file hil-calibrate did not write (it is moved aside first)",
    )
    p.add_argument(
        "--single-group",
        action="store_true",
        help="all points in one channel group with point_id / op_id channels (one tidy "
        "to_dataframe()); default: one group per point, named after it",
    )
    p.add_argument(
        "--points", default=None, metavar="IDS", help="only these point ids, e.g. 0,3,5-9"
    )
    add_json(p)
    p.set_defaults(func=_export)


def add_cluster_args(p: argparse.ArgumentParser) -> None:
    """``--workers N`` and ``--scheduler tcp://HOST:PORT`` (Dask distributed benches)."""
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="run the points on N workers of a local Dask cluster, each with its own plant "
        "(default: the campaign's [bench] workers; neither: one plant, no cluster)",
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="tcp://HOST:PORT",
        help="run the points on the workers of this running Dask scheduler",
    )


def _run(args: argparse.Namespace) -> int:
    from calibrate import pipeline
    from calibrate.cli.text import bench_text
    from calibrate.rundir import RunDir

    campaign = pipeline.load_campaign(args.campaign)
    stem = Path(args.campaign).stem
    store = Path(args.store) if args.store else Path.cwd() / f"{stem}.db"
    res = pipeline.bench(
        campaign,
        RunDir.of(plan=args.plan, store=store),
        address=args.plant,
        limit_points=args.limit_points,
        force_new=args.force_new,
        progress=args.progress,
        workers=args.workers,
        scheduler=args.scheduler,
    )
    emit(args, res.as_dict(), bench_text(res.summary))
    return 0


def _status(args: argparse.Namespace) -> int:
    from calibrate.cli.text import status_text
    from calibrate.fitting import open_store
    from calibrate.jsonio import to_jsonable

    with open_store(args.store) as store:
        counts = store.counts()
        meta = store.meta()
        ev = store.last_events(args.events)
    payload = {
        "store": args.store,
        "campaign": meta.get("name"),
        "hash": meta.get("hash"),
        "created": meta.get("created"),
        "package_version": meta.get("package_version"),
        "counts": counts,
        "last_events": to_jsonable(ev.to_dict("records")),
    }
    emit(args, payload, status_text(payload))
    return 0


def _export(args: argparse.Namespace) -> int:
    from bench.mdf import export_mdf, parse_points
    from calibrate.fitting import open_store
    from calibrate.outputs import guard_file

    points = parse_points(args.points) if args.points is not None else None
    guard_file(args.output, force=args.force, flag="-o")
    with open_store(args.store) as store:
        info = export_mdf(store, args.output, points=points, single_group=args.single_group)
    emit(
        args,
        info,
        f"wrote {info['path']}: {info['points']} points in {info['groups']} group(s), "
        f"{info['channels']} channels, {info['samples']} samples",
    )
    return 0
