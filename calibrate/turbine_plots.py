"""Plots of the turbine scenarios (``calibrate plant simulate ... --plot FILE.png``)."""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from calibrate.outputs import PNG_METADATA
from plant.fileio import atomic_write_bytes

#: Panels per model: (y label, [(trace key, legend, scale)]).
PANELS = {
    "turbojet": (
        ("PLA deg / altitude km", [("pla_deg", "PLA", 1.0), ("altitude_m", "altitude", 1e-3)]),
        ("speed %", [("n_pct", "N", 1.0)]),
        ("CPR", [("cpr", "CPR", 1.0), ("cpr_dem", "demand", 1.0)]),
        ("fuel kg/s", [("fuel_cmd_kg_s", "command", 1.0), ("fuel_kg_s", "metered", 1.0)]),
        ("TIT degC / thrust kN", [("tit_c", "TIT/1000", 1e-3), ("thrust_kn", "thrust", 1.0)]),
        ("min-max winner", [("active_loop", "0 pla 1 nmax 2 acc 3 dec", 1.0)]),
    ),
    "gt-2shaft": (
        ("load MW", [("load_dem_mw", "demand", 1.0), ("power_mw", "PT power", 1.0)]),
        ("speed %", [("n_gg_pct", "N_GG", 1.0), ("n_pt_pct", "N_PT", 1.0)]),
        ("fuel kg/s", [("fuel_cmd_kg_s", "command", 1.0), ("fuel_kg_s", "after valve", 1.0)]),
        ("degC", [("tit_c", "TIT", 1.0), ("egt_c", "EGT", 1.0)]),
        ("VIGV deg", [("vigv_deg", "VIGV", 1.0)]),
        ("min-max winner", [("active_loop", "0 req 1 nptmax 2 nggmax 3 acc 4 dec", 1.0)]),
    ),
}


def plot_traces(
    model: str,
    traces: Sequence[tuple[str, dict[str, np.ndarray]]],
    path: str | Path,
    title: str,
) -> None:
    """Write a PNG with one panel per group of :data:`PANELS`, one line per (label, trace)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = PANELS[model]
    fig, axes = plt.subplots(len(panels), 1, figsize=(9, 2.0 * len(panels)), sharex=True)
    for ax, (ylabel, lines) in zip(axes, panels, strict=True):
        for label, tr in traces:
            for key, name, scale in lines:
                if key in tr:
                    tag = f"{name} ({label})" if len(traces) > 1 else name
                    ax.plot(tr["time_s"], np.asarray(tr[key]) * scale, label=tag, lw=1.0)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=7)
    axes[-1].set_xlabel("time s")
    fig.suptitle(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, metadata=PNG_METADATA)
    plt.close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())
