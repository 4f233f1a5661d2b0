"""``calibrate bench run | status | export-mdf``: run a campaign's plan on the plant.

``run`` resolves everything once (campaign, plan, store, plant address), refuses a plan that
does not match the campaign before the plant is touched, starts the embedded plant server when
the address is ``embedded``, and calls :class:`bench.runner.CampaignRunner`.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

from calibrate.cli import add_json, emit
from plant.errors import ConfigError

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
        type=int,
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
    p.add_argument("--events", type=int, default=10, metavar="N", help="last N limit events")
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


# ---------------------------------------------------------------------------------------------
def _load_plan(args: argparse.Namespace, campaign: Any) -> Any:
    from calibrate import planning

    if args.plan:
        from plans.io import read_plan

        if not Path(args.plan).exists():
            raise ConfigError(f"plan file {args.plan!r} does not exist", key="--plan")
        plan = read_plan(args.plan)
    else:
        plan = planning.plan_from_campaign(campaign)
    planning.check_plan(plan, campaign)
    return plan


def _run(args: argparse.Namespace) -> int:
    from bench.runner import run_campaign
    from calibrate.benchspec import bench_spec
    from calibrate.campaign import load_file

    path = Path(args.campaign)
    campaign = load_file(path)
    text = path.read_text(encoding="utf-8")
    plan = _load_plan(args, campaign)  # refused here, before the plant is touched
    store_path = Path(args.store) if args.store else Path.cwd() / f"{path.stem}.db"
    summary = run_campaign(
        bench_spec(campaign, text),
        plan,
        store_path,
        address=args.plant,
        limit_points=args.limit_points,
        force_new=args.force_new,
        progress=args.progress,
        workers=args.workers,
        scheduler=args.scheduler,
    )
    c = summary["counts"]
    lines = [
        f"store {summary['store']}: {c['done']} done, {c['infeasible']} infeasible, "
        f"{c['unstable']} unstable, {c['failed']} failed, {c['pending']} pending "
        f"(of {c['total']})"
    ]
    if summary.get("ran"):
        lines.append(
            f"ran {summary['ran']} points in {summary['wall_s']:.1f} s wall "
            f"({summary['points_per_min']:.1f} points/min, "
            f"{summary['sim_s']:.0f} s sim time, {summary['reconnects']} reconnects)"
        )
    emit(args, summary, "\n".join(lines))
    return 0


def _status(args: argparse.Namespace) -> int:
    from bench.store import Store

    with Store.open(args.store, readonly=True) as store:
        counts = store.counts()
        meta = store.meta()
        ev = store.last_events(args.events)
    events = [
        {k: (v.item() if hasattr(v, "item") else v) for k, v in r.items()}
        for r in ev.to_dict("records")
    ]
    payload = {
        "store": args.store,
        "campaign": meta.get("name"),
        "hash": meta.get("hash"),
        "created": meta.get("created"),
        "package_version": meta.get("package_version"),
        "counts": counts,
        "last_events": events,
    }
    lines = [
        f"campaign {meta.get('name')} (sha256 {str(meta.get('hash'))[:12]}), store {args.store}"
    ]
    lines += [
        f"  {k:<10} {counts[k]}"
        for k in ("done", "infeasible", "unstable", "failed", "running", "pending", "total")
    ]
    if events:
        lines.append("last limit events:")
        lines += [
            f"  point {e['point_id']} t={e['time_s']:.2f} s {e['signal']} {e['level']} "
            f"{e['side']} {e['kind']} value {e['value']:.4g} (level {e['threshold']:.4g})"
            for e in events
        ]
    emit(args, payload, "\n".join(lines))
    return 0


def _export(args: argparse.Namespace) -> int:
    from bench.mdf import export_mdf
    from bench.store import Store

    with Store.open(args.store, readonly=True) as store:
        info = export_mdf(store, args.output)
    emit(
        args,
        info,
        f"wrote {info['path']}: {info['points']} points, {info['channels']} "
        f"channels, {info['samples']} samples",
    )
    return 0
