"""The plot of a scenario run: the trace's signals against time, one panel per group.

:func:`plot_scenario` draws the panels of the scenario's ``[plot]`` section (default: one
panel per input the scenario sets, then the signals its checks look at) and marks the
set-point times; the PNG is written atomically.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

from calibrate.outputs import PNG_METADATA
from plant.fileio import atomic_write_bytes
from plant.scenario import ScenarioResult

MAX_PANELS = 8


def default_panels(result: ScenarioResult) -> list[tuple[str, ...]]:
    """The panels of the scenario, or the set inputs and the checked signals."""
    sc = result.scenario
    if sc.plot_panels:
        return [tuple(p) for p in sc.plot_panels]
    names = [c.signal for c in sc.checks] + sc.signals_set()
    return [(n,) for n in dict.fromkeys(names)][:MAX_PANELS]


def plot_scenario(
    result: ScenarioResult,
    path: str | Path,
    panels: Sequence[Sequence[str]] | None = None,
    units: dict[str, str] | None = None,
) -> Path:
    """Write the trace of ``result`` as a PNG with one panel per signal group.

    Parameters
    ----------
    result : ScenarioResult
        From :func:`plant.scenario.run_scenario`.
    path : path-like
        The PNG file.
    panels : sequence of sequences of str, optional
        Signal names per panel (default :func:`default_panels`).
    units : dict, optional
        Signal name -> unit for the axis labels.

    Returns
    -------
    Path
        The file written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    trace = result.trace
    groups = [tuple(n for n in p if n in trace) for p in (panels or default_panels(result))]
    groups = [g for g in groups if g]
    units = units or {}
    fig = Figure(figsize=(10, 1.6 * len(groups) + 0.9))
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(groups), 1, sharex=True, squeeze=False)[:, 0]
    t = trace["time_s"].to_numpy()
    marks = sorted({s.t_s for s in result.scenario.setpoints})
    for ax, group in zip(axes, groups, strict=True):
        for name in group:
            ax.plot(t, trace[name].to_numpy(), lw=1.1, label=name)
        for m in marks:
            ax.axvline(m, color="0.75", lw=0.7, ls="--", zorder=0)
        unit_set = {units.get(n, "") for n in group}
        ax.set_ylabel(unit_set.pop() if len(unit_set) == 1 else "", fontsize=8)
        ax.legend(fontsize=7, loc="upper right", frameon=False)
        ax.grid(True, lw=0.3)
        ax.tick_params(labelsize=7)
    axes[-1].set_xlabel("time (s)", fontsize=8)
    n_pass = sum(c.passed for c in result.checks)
    fig.suptitle(
        f"{result.model}: scenario {result.scenario.name} ({n_pass}/{len(result.checks)} "
        "checks passed)",
        fontsize=9,
    )
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, metadata=PNG_METADATA)
    return atomic_write_bytes(Path(path), buf.getvalue())
