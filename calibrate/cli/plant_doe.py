"""``calibrate plant doe --model gt-2shaft``: transient DoE of the governor gains."""

from __future__ import annotations

import argparse
from pathlib import Path

from calibrate.cli import add_json, emit
from plant.errors import ConfigError


def register(psub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``calibrate plant doe``."""
    p = psub.add_parser(
        "doe",
        parents=[common],
        help="transient DoE: gt-2shaft governor gains from a scripted load manoeuvre",
        description="Design over the PT governor's Kp and Ki, the load-steps manoeuvre per "
        "point, quadratic models of settling time, fuel oscillation and overshoot, the gains "
        "with the shortest settling inside the limits (checked by a run), exported as labels.",
    )
    p.add_argument("--model", default="gt-2shaft", help="plant (only gt-2shaft)")
    p.add_argument("--points", type=int, default=16, help="design points (default 16)")
    p.add_argument("--sampling-ms", type=int, default=75, help="controller period (default 75)")
    p.add_argument("--af-max-pct", type=float, default=6.0, help="fuel oscillation limit")
    p.add_argument("--overshoot-max-pct", type=float, default=5.6, help="N_PT overshoot limit")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-o", "--out", default=None, metavar="FILE", help="labels (.dcm/.cdfx/.csv)")
    add_json(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handler."""
    if args.model != "gt-2shaft":
        raise ConfigError(f"--model {args.model}: the gain DoE is for gt-2shaft", key="--model")
    if not 5 <= args.sampling_ms <= 500:
        raise ConfigError("--sampling-ms must be 5 .. 500", key="--sampling-ms")
    out = Path(args.out) if args.out else None
    if out is not None:
        from plant.ecu.formats import format_for_path

        format_for_path(out)  # unknown suffix -> ConfigError before the runs
    from calibrate.turbine_doe import export, run_gain_doe

    res = run_gain_doe(
        n_points=args.points,
        sampling_ms=args.sampling_ms,
        af_max_pct=args.af_max_pct,
        overshoot_max_pct=args.overshoot_max_pct,
        seed=args.seed,
    )
    if out is not None:
        export(res, out)
    payload = {
        "best": res.best,
        "predicted": res.predicted,
        "measured": res.measured,
        "limits": res.limits,
        "points": res.table.to_dict(orient="records"),
        "out": str(out) if out else None,
    }
    lines = [
        f"gt-2shaft governor gain DoE, {args.points} points, T_s {args.sampling_ms} ms",
        res.table.round(3).to_string(index=False),
        f"best Kp {res.best['gov_kp']:.2f}  Ki {res.best['gov_ki']:.2f}",
        "  predicted " + "  ".join(f"{k} {v:.3f}" for k, v in res.predicted.items()),
        "  measured  " + "  ".join(f"{k} {v:.3f}" for k, v in res.measured.items()),
    ]
    if out is not None:
        lines.append(f"labels: {out}")
    emit(args, payload, "\n".join(lines))
    return 0
