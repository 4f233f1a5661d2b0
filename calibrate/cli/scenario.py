"""``calibrate plant simulate --scenario NAME|FILE``: run a scenario on a family plant.

Prints the scenario's checkpoint figures (value, time, expectation, PASS / FAIL); ``--out``
writes the trace (CSV or Parquet), ``--plot`` a PNG of the trace. Exit 0 when every check
passes, 3 when a check fails (the run itself worked), 2 on bad input.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from calibrate.cli import emit

EXIT_CHECKS_FAILED = 3


def _check_plot(path: str | None, force: bool = False) -> Path | None:
    from calibrate.outputs import check_png

    return check_png(path, force=force)


def run_scenario_cmd(
    args: argparse.Namespace, check_out: Any, write_trace: Any, default_model: str
) -> int:
    """Handler of ``calibrate plant simulate --scenario`` (the trace helpers are passed in).

    The plant is ``--model`` when it names another plant than the default, else the
    scenario's ``model`` (else the default)."""
    from plant.family import get_plant, plant_entry
    from plant.scenario import find_scenario, format_checks, load_file, run_scenario

    given = args.model if args.model != default_model else None
    if given is not None:
        plant_entry(given)  # unknown model: exit 2 naming the family
    sc = load_file(find_scenario(args.scenario, given))
    model = given or sc.model or default_model
    plant_entry(model)
    out = check_out(args.out, getattr(args, "force", False))
    plot = _check_plot(args.plot, getattr(args, "force", False))
    plant = get_plant(model)
    try:
        result = run_scenario(sc, plant)
    finally:
        plant.close()
    if out is not None:
        write_trace(result.trace, out)
    if plot is not None:
        from calibrate.scenario_plot import plot_scenario

        plot_scenario(result, plot, units={s.name: s.unit for s in plant.signals()})
    n_pass = sum(c.passed for c in result.checks)
    payload = {
        "scenario": sc.name,
        "model": model,
        "source": sc.source,
        "duration_s": sc.duration_s,
        "passed": result.passed,
        "checks": [c.as_dict() for c in result.checks],
        "clamped": result.clamped,
        "wall_s": result.wall_s,
        "rows": len(result.trace),
        "out": str(out) if out else None,
        "plot": str(plot) if plot else None,
    }
    lines = [f"scenario {sc.name} on {model}: {sc.description}".rstrip(": ")]
    lines += format_checks(result.checks)
    lines.append(
        f"  {n_pass}/{len(result.checks)} checks passed; {sc.duration_s:g} s simulated in "
        f"{result.wall_s:.2f} s wall"
    )
    if result.clamped:
        lines.append(f"  inputs clamped to their range: {', '.join(result.clamped)}")
    if out is not None:
        lines.append(f"  trace {out} ({len(result.trace)} rows)")
    if plot is not None:
        lines.append(f"  plot  {plot}")
    emit(args, payload, "\n".join(lines))
    if not result.passed:
        sys.stderr.write(f"scenario {sc.name}: {len(result.checks) - n_pass} check(s) failed\n")
        return EXIT_CHECKS_FAILED
    return 0
