"""``calibrate plan CAMPAIGN.toml [-o plan.csv] [--json] [--plot design.png]``.

Makes the campaign's DoE plan, prints its quality metrics (per operating point and overall),
optionally writes ``plan.csv`` + ``plan.toml`` and a pair plot. With ``--check PLAN.csv`` it
validates an existing plan file against the campaign instead; with ``--augment PLAN.csv`` it
adds a stage of new points to an existing plan (staged DoE).
"""

from __future__ import annotations

import argparse
import logging
from typing import Any

from calibrate.cli import add_json, emit

log = logging.getLogger(__name__)

_COLS = [
    ("n_points", "n", "{:d}"),
    ("points_per_parameter", "n/p", "{:.2f}"),
    ("d_efficiency", "D-eff", "{:.4f}"),
    ("condition_number", "cond", "{:.2f}"),
    ("min_distance", "min dist", "{:.4f}"),
    ("cl2_discrepancy", "CL2", "{:.5f}"),
    ("replicates", "reps", "{:d}"),
]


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
    p.add_argument("--seed", type=int, default=None, help="override [campaign].seed for this plan")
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
        type=int,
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
    add_json(p)
    p.set_defaults(func=run)


def _fmt(v: Any, spec: str) -> str:
    if v is None:
        return "-"
    try:
        return spec.format(v)
    except (ValueError, TypeError):
        return str(v)


def _table(plan: Any) -> str:
    q = plan.meta.get("quality", {})
    ops = plan.operating_points.set_index("op_id")
    head = ["op", "speed_rpm", "torque_nm", "weight"] + [c[1] for c in _COLS]
    rows = []
    for g in q.get("per_op", []):
        o = g["op_id"]
        rows.append(
            [
                str(o),
                f"{ops.loc[o, 'speed_rpm']:.0f}",
                f"{ops.loc[o, 'torque_nm']:.1f}",
                f"{ops.loc[o, 'weight']:.3f}",
            ]
            + [_fmt(g.get(k), s) for k, _, s in _COLS]
        )
    s = q.get("summary", {})
    label = "worst" if rows else "all"  # n is the total, the other columns the worst case
    rows.append([label, "", "", ""] + [_fmt(s.get(k), s_) for k, _, s_ in _COLS])
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(head, widths, strict=True))]
    for i, r in enumerate(rows):
        if i == len(rows) - 1 and len(rows) > 1:
            lines.append("  ".join("-" * w for w in widths))
        lines.append("  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)))
    return "\n".join(lines)


def _augment(args: argparse.Namespace, camp: Any) -> Any:
    from calibrate import planning
    from plans import io as pio
    from plans.augment import augment
    from plant.errors import ConfigError

    old = pio.read_plan(args.augment)
    planning.check_plan(old, camp)
    try:
        bad = [int(x) for x in args.infeasible.replace(" ", "").split(",") if x]
    except ValueError:
        raise ConfigError(
            f"--infeasible: expected comma-separated point ids, got {args.infeasible!r}",
            key="--infeasible",
        ) from None
    with planning.single_threaded_blas():
        return augment(
            old,
            args.new,
            method=args.method,
            infeasible=bad or None,
            constraints=planning.constraints(camp),
            model_order=camp.design.model_order,
            seed=camp.campaign.seed,
        )


def run(args: argparse.Namespace) -> int:
    """Handler of ``calibrate plan``."""
    from calibrate import campaign as cmp
    from calibrate import planning
    from plans import io as pio

    camp = cmp.load_file(args.campaign)
    if args.seed is not None:
        camp = camp.model_copy(
            update={"campaign": camp.campaign.model_copy(update={"seed": int(args.seed)})}
        )
    if args.check:
        plan = pio.read_plan(args.check)
        planning.check_plan(plan, camp)
        payload = {
            "campaign": camp.campaign.name,
            "plan": str(args.check),
            "ok": True,
            "n_points": len(plan),
            "stages": sorted(plan.points["stage"].unique()),
            "quality": plan.meta.get("quality", {}).get("summary", {}),
        }
        emit(
            args,
            payload,
            f"{args.check}: {len(plan)} points match campaign "
            f"{camp.campaign.name!r} (factors, bounds, constraints)",
        )
        return 0
    plan = _augment(args, camp) if args.augment else planning.plan_from_campaign(camp)
    written = None
    if args.output:
        written = [str(p) for p in pio.write_plan(plan, args.output)]
    plot = str(planning.plot_plan(plan, args.plot, seed=camp.campaign.seed)) if args.plot else None
    q = plan.meta["quality"]
    payload = {
        "campaign": camp.campaign.name,
        "design": plan.meta["design"],
        "scope": plan.scope,
        "seed": plan.meta["seed"],
        "n_points": len(plan),
        "n_operating_points": int(plan.points["op_id"].nunique()),
        "model_order": plan.meta["parameters"]["model_order"],
        "quality": q["summary"],
        "per_op": q["per_op"],
        "files": written,
        "plot": plot,
    }
    stages = sorted(int(x) for x in plan.points["stage"].unique())
    payload["stages"] = stages
    text = [
        f"plan {camp.campaign.name!r}: {plan.meta['design']} ({plan.scope}), "
        f"{len(plan)} points over {payload['n_operating_points']} operating points, "
        f"model order {payload['model_order']} ({q['summary'].get('n_parameters')} "
        f"parameters), seed {plan.meta['seed']}"
        + (f", stages {stages[0]}..{stages[-1]}" if len(stages) > 1 else ""),
        _table(plan),
    ]
    notes = plan.meta.get("notes", {})
    if notes.get("replaced_infeasible"):
        text.append(
            f"{notes['replaced_infeasible']} design points outside the constraints "
            "were replaced by feasible ones"
        )
    payload["notes"] = notes
    if written:
        text.append(f"wrote {written[0]} and {written[1]}")
    if plot:
        text.append(f"wrote {plot}")
    emit(args, payload, "\n".join(text))
    return 0
