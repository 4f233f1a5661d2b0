"""``calibrate run CAMPAIGN.toml [-o DIR]`` and ``calibrate demo [DIR]``: the whole loop.

Plan, bench (embedded plant over UDP by default), fit, optimise, export, validate, report —
each stage is the very subcommand a user would run by hand (``calibrate plan``, ``calibrate
bench run`` ...), called in-process with ``--json`` so that ``run`` adds no second code path.
Every stage writes into DIR; re-running the same command resumes: the plan is reused, the
bench store resumes where it stopped, and the later stages are redone from the store.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from calibrate.cli import add_json, emit
from plant.errors import ConfigError

log = logging.getLogger(__name__)

_EXT = {"dcm": "dcm", "cdfx": "cdfx", "csv": "csv", "json": "json"}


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
    p.add_argument("campaign", metavar="CAMPAIGN.toml", help="campaign file")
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
        type=int,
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
    from calibrate.cli.bench_cmd import add_cluster_args

    add_cluster_args(p)
    add_json(p)


def _stage(argv: list[str]) -> dict[str, Any]:
    """Run one subcommand in-process with ``--json`` and return its JSON object."""
    from calibrate.cli import build_parser

    args = build_parser().parse_args([*argv, "--json"])
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = args.func(args)
    if rc:
        raise RuntimeError(f"stage {' '.join(argv[:2])} exited {rc}")
    text = buf.getvalue().strip().splitlines()
    return json.loads(text[-1]) if text else {}


def run_campaign(
    campaign_path: str | Path,
    out_dir: str | Path,
    *,
    plant: str | None = None,
    limit_points: int | None = None,
    progress: bool | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
) -> dict[str, Any]:
    """Run the whole loop for ``campaign_path`` into ``out_dir``; return the summary."""
    from calibrate.campaign import load_file

    cpath = Path(campaign_path)
    camp = load_file(cpath)  # bad input stops here, before anything is written
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    c = str(cpath)
    plan, store, models = out / "plan.csv", out / "store.db", out / "models"
    result, valdir, repdir = out / "result", out / "validation", out / "report"
    times: dict[str, float] = {}
    summary: dict[str, Any] = {"campaign": camp.campaign.name, "output": str(out), "stages": times}

    def timed(name: str, argv: list[str]) -> dict[str, Any]:
        t0 = time.perf_counter()
        log.info("stage %s: calibrate %s", name, " ".join(argv))
        _progress(f"[{name}] calibrate {' '.join(argv)}")
        res = _stage(argv)
        times[name] = round(time.perf_counter() - t0, 2)
        return res

    if not plan.exists():
        summary["plan"] = timed("plan", ["plan", c, "-o", str(plan)])
    else:
        times["plan"] = 0.0
    bench_argv = ["bench", "run", c, "--plan", str(plan), "--store", str(store)]
    if plant:
        bench_argv += ["--plant", plant]
    if limit_points is not None:
        bench_argv += ["--limit-points", str(limit_points)]
    if progress is not None:
        bench_argv += ["--progress" if progress else "--no-progress"]
    if workers is not None:
        bench_argv += ["--workers", str(workers)]
    if scheduler:
        bench_argv += ["--scheduler", scheduler]
    bench = timed("bench", bench_argv)
    counts = bench["counts"]
    summary["bench"] = {
        "counts": counts,
        "ran": bench.get("ran", 0),
        "points_per_min": bench.get("points_per_min"),
        "wall_s": bench.get("wall_s"),
    }
    if counts.get("pending", 0) + counts.get("running", 0) > 0:
        summary["complete"] = False
        summary["files"] = [str(plan), str(store)]
        return summary
    fit = timed("fit", ["fit", "--store", str(store), c, "--models-dir", str(models)])
    summary["models"] = [
        {k: r.get(k) for k in ("response", "model", "scope", "n", "rmse", "r2", "loo_rmse")}
        for r in fit["responses"]
    ]
    opt = timed(
        "optimise",
        ["optimise", "--store", str(store), c, "-o", str(result), "--models-dir", str(models)],
    )
    summary["optimise"] = {
        "totals": opt.get("totals"),
        "budget": opt.get("budget"),
        "binding": opt.get("binding"),
    }
    files = [str(plan), str(store), str(models), str(result)]
    t0 = time.perf_counter()
    for fmt in camp.export.formats:
        target = out / f"calibration.{_EXT[fmt]}"
        _stage(["export", str(result), "--format", fmt, "-o", str(target), "--campaign", c])
        files.append(str(target))
    times["export"] = round(time.perf_counter() - t0, 2)
    val = timed("validate", ["validate", "--cal", str(result), "--campaign", c, "-o", str(valdir)])
    summary["validate"] = _validation_summary(val)
    files.append(str(valdir))
    rep = timed(
        "report",
        [
            "report",
            "--store",
            str(store),
            "--result",
            str(result),
            "--validation",
            str(valdir),
            "-o",
            str(repdir),
        ],
    )
    files.append(rep.get("path", str(repdir / "report.html")))
    summary["files"] = files
    summary["complete"] = True
    summary["wall_s"] = round(sum(times.values()), 2)
    return summary


def _validation_summary(val: dict[str, Any]) -> dict[str, Any]:
    runs = val.get("runs", [])
    keys = ("fuel_l_100km", "co2_g_km", "nox_mg_km", "soot_mg_km", "t_exh_max_c")
    out: dict[str, Any] = {}
    for r in runs:
        s = r.get("summary", r)
        out[r.get("name", r.get("label", f"run{len(out)}"))] = {k: s.get(k) for k in keys}
    return out


def _progress(msg: str) -> None:
    sys.stderr.write(msg + "\n")
    sys.stderr.flush()


def _text(s: dict[str, Any]) -> str:
    lines = [f"campaign {s['campaign']} -> {s['output']}"]
    c = s["bench"]["counts"]
    lines.append(
        f"points: {c.get('done', 0)} measured, {c.get('infeasible', 0)} infeasible, "
        f"{c.get('unstable', 0)} unstable, {c.get('failed', 0)} failed, "
        f"{c.get('pending', 0)} pending (of {c.get('total', 0)})"
    )
    if not s.get("complete"):
        lines.append("not complete: re-run the same command to measure the remaining points")
        return "\n".join(lines)
    lines.append("models:")
    lines.append(f"  {'response':<12} {'model':<6} {'n':>4} {'R2':>8} {'LOO RMSE':>10}")
    for m in s["models"]:
        r2 = "-" if m["r2"] is None else f"{m['r2']:.4f}"
        loo = "-" if m["loo_rmse"] is None else f"{m['loo_rmse']:.4g}"
        lines.append(f"  {m['response']:<12} {m['model']:<6} {m['n']:>4} {r2:>8} {loo:>10}")
    val = s.get("validate", {})
    if val:
        keys = ("fuel_l_100km", "co2_g_km", "nox_mg_km", "soot_mg_km", "t_exh_max_c")
        names = list(val)
        lines.append("drive cycle: " + "  ".join(f"{n:>14}" for n in ["", *names]))
        for k in keys:
            vals = ["-" if val[n].get(k) is None else f"{val[n][k]:.4g}" for n in names]
            lines.append(f"             {k:>14}" + "".join(f"  {v:>14}" for v in vals))
    lines.append("stage wall times: " + ", ".join(f"{k} {v:.1f} s" for k, v in s["stages"].items()))
    lines.append("files:")
    lines += [f"  {f}" for f in s["files"]]
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    from calibrate.campaign import load_file

    out = args.output
    if out is None:
        out = f"{load_file(args.campaign).campaign.name}-run"
    summary = run_campaign(
        args.campaign,
        out,
        plant=args.plant,
        limit_points=args.limit_points,
        progress=args.progress,
        workers=args.workers,
        scheduler=args.scheduler,
    )
    emit(args, summary, _text(summary))
    return 0


def _demo(args: argparse.Namespace) -> int:
    from calibrate.campaign import example_path

    src = example_path(args.example)
    if not src.is_file():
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
    summary = run_campaign(
        target,
        d / "run",
        plant=args.plant,
        limit_points=args.limit_points,
        progress=args.progress,
        workers=args.workers,
        scheduler=args.scheduler,
    )
    summary["campaign_file"] = str(target)
    emit(args, summary, _text(summary))
    return 0
