"""``calibrate transient STUDY.toml [--out DIR] [--json]``: a transient DoE study.

Runs the study's scenario once per design point on the plant, fits the responses, picks the
best setting, verifies it on the plant and (with ``--out``) writes ``points.csv`` and the
calibration labels. Exit 0 when the verification run meets the bounds, 3 when it does not,
2 on bad input, 1 when no candidate meets the bounds.
"""

from __future__ import annotations

import argparse
import sys

from calibrate.cli import add_json, emit

EXIT_NOT_VERIFIED = 3


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``calibrate transient``."""
    p = sub.add_parser(
        "transient",
        parents=[common],
        help="transient DoE: controller gains against a scripted manoeuvre (scenario)",
        description="Vary plant inputs (e.g. controller gains) over a space-filling design, "
        "run a scenario per point, model the responses from its checks, choose the best "
        "setting, verify it and export it as calibration labels.",
    )
    p.add_argument("study", metavar="STUDY.toml", help="study file (see calibrate/transient.py)")
    p.add_argument("--out", default=None, metavar="DIR", help="write points.csv and the labels")
    add_json(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handler of ``calibrate transient``."""
    from calibrate.transient import load_file, run_study

    study = load_file(args.study)
    res = run_study(study, out_dir=args.out)
    s = study.study
    lines = [f"study {s.name} on {s.model}: {len(res.points)} runs of scenario {s.scenario}"]
    lines.append(f"  unstable points: {int((~res.points['stable']).sum())}")
    for r, q in res.quality.items():
        lines.append(
            f"  model {r:<16} n={q['n']:<3} R2(cv)={q['r2_cv']:6.3f} RMSE(cv)={q['rmse_cv']:.4g}"
        )
    lines.append("  best setting: " + ", ".join(f"{k}={v:.4g}" for k, v in res.best.items()))
    for r in study.responses:
        lines.append(
            f"    {r:<16} predicted {res.predicted[r]:10.4g}   measured {res.measured[r]:10.4g}"
        )
    lines.append(f"  verified on the plant: {'yes' if res.verified else 'NO'}")
    if res.label_file:
        lines.append(f"  labels {res.label_file}")
    lines.append(f"  wall time {res.wall_s:.1f} s")
    emit(args, res.as_dict(), "\n".join(lines))
    if not res.verified:
        sys.stderr.write(f"study {s.name}: the best setting misses a bound on the plant\n")
        return EXIT_NOT_VERIFIED
    return 0


def run_campaign(args: argparse.Namespace) -> int:
    """``calibrate run STUDY.toml``: the transient campaign through the bench
    (:mod:`calibrate.transient_run`). Exit 0 when the chosen setting met the bounds on the
    bench, 3 when it did not."""
    from pathlib import Path

    from calibrate.outputs import safe_name
    from calibrate.transient import load_file
    from calibrate.transient_run import run as run_transient
    from plant.errors import ConfigError

    for flag, value in (("--workers", args.workers), ("--scheduler", args.scheduler)):
        if value is not None:
            raise ConfigError(
                f"{flag}: a transient campaign runs on one plant (no cluster)", key=flag
            )
    study = load_file(args.campaign)
    out = Path(args.output) if args.output else Path(f"{safe_name(study.study.name)}-run")
    res = run_transient(
        study,
        out,
        force=args.force,
        address=args.plant,
        limit_points=args.limit_points,
        progress=args.progress,
        on_stage=lambda m: (sys.stderr.write(m + "\n"), sys.stderr.flush()),
    )
    summary = res.as_dict()
    emit(args, summary, run_text(summary))
    if res.complete and not res.verified:
        sys.stderr.write(f"campaign {study.study.name}: the best setting misses a bound\n")
        return EXIT_NOT_VERIFIED
    return 0


def run_text(s: dict) -> str:
    """The text of ``calibrate run STUDY.toml``."""
    lines = [f"transient campaign {s['campaign']} on {s['model']}: {s['output']}"]
    b = s.get("bench")
    if b:
        c = b["counts"]
        lines.append(
            f"  bench: {b['ran']} manoeuvres run ({b['plant'] or 'nothing to run'}); "
            + ", ".join(f"{k} {c[k]}" for k in ("done", "unstable", "infeasible", "failed"))
            + f"; pending {c['pending'] + c['running']}"
        )
    if not s["complete"]:
        lines.append("  incomplete: re-run the same command to resume")
        return "\n".join(lines)
    for r, q in s["models"].items():
        lines.append(
            f"  model {r:<16} n={q['n']:<3} R2(cv)={q['r2_cv']:6.3f} RMSE(cv)={q['rmse_cv']:.4g}"
        )
    o = s["optimise"]
    lines.append("  best setting: " + ", ".join(f"{k}={v:.4g}" for k, v in o["best"].items()))
    v = s["validate"]
    lines.append(f"  {'response':<16} {'predicted':>10} {'bench':>10} {'new':>10} {'baseline':>10}")
    for r in o["predicted"]:
        lines.append(
            f"  {r:<16} {o['predicted'][r]:10.4g} {o['measured'][r]:10.4g} "
            f"{v['new']['responses'][r]:10.4g} {v['baseline']['responses'][r]:10.4g}"
        )
    lines.append(
        f"  bounds met on the bench: {'yes' if o['verified'] else 'NO'}; with the exported "
        f"labels: {'yes' if v['meets_bounds'] else 'NO'} (baseline: "
        f"{'yes' if v['baseline_meets_bounds'] else 'no'}); {v['objective']} better than the "
        f"baseline: {'yes' if v['better_than_baseline'] else 'NO'}"
    )
    lines.append(f"  labels {s['labels']}")
    lines.append("  stages: " + ", ".join(f"{k} {t:.1f} s" for k, t in s["stages"].items()))
    return "\n".join(lines)
