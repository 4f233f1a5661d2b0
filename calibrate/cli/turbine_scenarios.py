"""``calibrate plant simulate --model turbojet | gt-2shaft --scenario NAME [--hil]``.

The turbine scenarios of issue 16: the turbojet's flight manoeuvre (or SLS power-lever
step) and the two-shaft gas turbine's load steps at one or more sampling times, MIL or HIL
(controller in this process, engine served in another over the rig link), printing the
checkpoint figures and optionally plotting the traces.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from calibrate.cli import emit
from plant.errors import ConfigError

MODELS = ("turbojet", "gt-2shaft")
#: Exit code when a checkpoint is missed (as ``calibrate run`` / ``plant simulate --scenario``).
EXIT_MISSED = 3
DEFAULT_SCENARIO = {"turbojet": "flight-manoeuvre", "gt-2shaft": "load-steps"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add the turbine options to ``calibrate plant simulate`` (each only once)."""
    have = set(p._option_string_actions)  # another plant may have added --scenario/--plot

    def add(flag: str, **kw: Any) -> None:
        if flag not in have:
            p.add_argument(flag, **kw)

    add(
        "--scenario",
        default=None,
        help="named scenario (turbojet: flight-manoeuvre, pla-step; gt-2shaft: load-steps)",
    )
    add("--plot", default=None, metavar="FILE.png", help="plot the traces to FILE.png")
    add(
        "--sampling-ms",
        default="53",
        help="gt-2shaft controller sampling time(s), ms: "
        "53, 75, 102 or a comma list for the sweep (default 53)",
    )
    add(
        "--hil",
        action="store_true",
        help="controller in this process at its own period, engine served in real time by "
        "'python -m plant serve' over the plant link (UDP, loopback)",
    )
    add(
        "--emulate-hil",
        action="store_true",
        help="turbojet MIL with the rig's emulated I/O "
        "(one-tick delay, 12-bit quantisation, slower servo)",
    )


def handles(args: argparse.Namespace) -> bool:
    """A turbine model with one of its named scenarios (or none): this module runs it; a
    scenario file goes to the generic scenario runner."""
    if args.model not in MODELS:
        return False
    from plant.gasturbine.scenarios import SCENARIOS as GT
    from plant.turbojet.scenarios import SCENARIOS as TJ

    sc = args.scenario
    return sc is None or sc in (TJ if args.model == "turbojet" else GT) or not Path(sc).suffix


def _check(args: argparse.Namespace) -> tuple[str, Path | None, list[int]]:
    from plant.gasturbine.scenarios import parse_sampling

    scenario = args.scenario or DEFAULT_SCENARIO[args.model]
    from plant.gasturbine.scenarios import SCENARIOS as GT
    from plant.turbojet.scenarios import SCENARIOS as TJ

    names = TJ if args.model == "turbojet" else GT
    if scenario not in names:
        raise ConfigError(
            f"--scenario {scenario}: {args.model} scenarios are {', '.join(names)} (or a "
            ".toml/.csv scenario file)",
            key="--scenario",
        )
    from calibrate.outputs import check_png

    plot = check_png(args.plot, force=getattr(args, "force", False))
    periods = parse_sampling(args.sampling_ms)
    return scenario, plot, periods


def run(args: argparse.Namespace) -> int:
    """Handler for the turbine models."""
    scenario, plot, periods = _check(args)
    if args.model == "turbojet":
        from plant.turbojet.scenarios import run_scenario

        results = [run_scenario(scenario, hil=args.hil, emulate=args.emulate_hil)]
        labels = [results[0].mode]
        sweep: list = []
    else:
        from plant.gasturbine.scenarios import run_scenario, sweep_checks

        settings = None
        if getattr(args, "cal", None):
            from plant.ecu.formats import load_file
            from plant.gasturbine.controller import settings_from_labels

            cal = load_file(args.cal)
            values = {n: cal.value(n) for n in cal.names() if cal[n].kind == "value"}
            settings = settings_from_labels(values)
        results = [
            run_scenario(scenario, sampling_ms=ms, hil=args.hil, settings=settings)
            for ms in periods
        ]
        labels = [f"{r.mode} {ms} ms" for r, ms in zip(results, periods, strict=True)]
        sweep = sweep_checks(results, periods)
    if plot is not None:
        from calibrate.turbine_plots import plot_traces

        plot_traces(
            args.model,
            [(lab, r.trace) for lab, r in zip(labels, results, strict=True)],
            plot,
            f"{args.model}: {scenario}",
        )
    ok = all(r.ok for r in results) and all(c.ok for c in sweep)
    payload = {
        "model": args.model,
        "scenario": scenario,
        "runs": [
            {
                "label": lab,
                "figures": r.figures,
                "checks": [c.as_dict() for c in r.checks],
                "stats": r.stats,
            }
            for lab, r in zip(labels, results, strict=True)
        ],
        "sweep_checks": [c.as_dict() for c in sweep],
        "ok": ok,
        "plot": str(plot) if plot else None,
    }
    lines = []
    for lab, r in zip(labels, results, strict=True):
        lines.append(f"{args.model} {scenario} ({lab})")
        lines += [c.line() for c in r.checks]
        if r.stats:
            e = r.stats.get("engine", {})
            pace = e.get("pacing", {})
            late = pace.get("lateness", {})
            behind = r.stats.get("engine_behind_max_s", 0) * 1e3
            lines.append(
                f"  link: {e.get('commands', {}).get('cmd.SetPoint')} set-points, engine "
                f"{pace.get('overruns')} late steps of {pace.get('ticks')} (p99 "
                f"{late.get('p99_us', 0) / 1e3:.1f} ms), {pace.get('resyncs')} resyncs, "
                f"engine time behind by up to {behind:.0f} ms, watchdog trips "
                f"{e.get('watchdog_trips')}, controller overruns {r.stats.get('overrun_count')}, "
                f"wall {r.stats.get('wall_s', 0):.1f} s"
            )
    if sweep:
        lines.append(f"sampling sweep {', '.join(map(str, periods))} ms")
        for key in ("af_step1_pct", "af_drop_pct", "fuel_reversals_20_40", "npt_residual_pp_pct"):
            vals = "  ".join(f"{r.figures[key]:7.3f}" for r in results)
            lines.append(f"  {key:24s} {vals}")
        lines += [c.line() for c in sweep]
    lines.append("all checkpoints met" if ok else "CHECKPOINTS MISSED")
    if plot is not None:
        lines.append(f"plot: {plot}")
    emit(args, payload, "\n".join(lines))
    return 0 if ok else EXIT_MISSED
