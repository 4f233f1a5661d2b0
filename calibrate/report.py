"""Campaign reports: a self-contained HTML page with PNG figures.

The report shows what a calibration engineer looks at after a campaign: the design's two-factor
projections (measured, infeasible, unstable points), measured against predicted per response
with the leave-one-out error, response slices through the optimum, Pareto fronts, the filled
maps as heatmaps and surfaces, and the drive-cycle validation against the baseline.

Figures are written as PNG files into the output directory and embedded (base64) into
``report.html`` so the page can be mailed or archived on its own. Every figure function takes
plain data (DataFrames, arrays, :class:`~plant.ecu.caldata.Label`) and returns a matplotlib
``Figure``; :func:`build_report` gathers the data from a store and a result directory.
"""

from __future__ import annotations

import base64
import html
import io
import logging
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure  # figures without pyplot: no backend, no global state

from calibrate.outputs import PNG_METADATA
from plant.fileio import atomic_write_bytes

log = logging.getLogger(__name__)

_STATUS_STYLE = {
    "done": ("tab:blue", "o", "measured"),
    "infeasible": ("tab:red", "x", "infeasible"),
    "unstable": ("tab:orange", "^", "unstable"),
    "failed": ("black", "s", "failed"),
    "pending": ("lightgray", ".", "pending"),
}


def fig_design(
    points: pd.DataFrame, factors: Sequence[str], units: Mapping[str, str] | None = None
) -> Figure:
    """Pair plot of every two-factor projection of the design, coloured by point status.

    Parameters
    ----------
    points : DataFrame
        One row per plan point with the factor columns and optionally ``status``.
    factors : sequence of str
        Factor column names.
    units : mapping, optional
        Unit per factor for the axis labels.
    """
    units = units or {}
    k = len(factors)
    m = max(k - 1, 1)
    fig = Figure(figsize=(2.6 * m + 1, 2.6 * m + 1))
    axes = fig.subplots(m, m, squeeze=False)
    status = points["status"] if "status" in points else pd.Series("done", index=points.index)
    for i in range(1, k):
        for j in range(k - 1):
            ax = axes[i - 1][j]
            if j >= i:
                ax.set_visible(False)
                continue
            for st, (color, marker, label) in _STATUS_STYLE.items():
                sel = status == st
                if sel.any():
                    ax.scatter(
                        points.loc[sel, factors[j]],
                        points.loc[sel, factors[i]],
                        s=10,
                        c=color,
                        marker=marker,
                        label=label,
                        alpha=0.8,
                    )
            if i == k - 1:
                ax.set_xlabel(f"{factors[j]} [{units.get(factors[j], '')}]")
            if j == 0:
                ax.set_ylabel(f"{factors[i]} [{units.get(factors[i], '')}]")
    if k == 1:
        axes[0][0].hist(points[factors[0]], bins=20)
        axes[0][0].set_xlabel(factors[0])
    handles, labels = axes[0][0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="upper right")
    fig.suptitle("Design: two-factor projections")
    fig.tight_layout()
    return fig


def fig_measured_vs_predicted(
    measured: np.ndarray,
    predicted: np.ndarray,
    loo: np.ndarray | None,
    name: str,
    unit: str = "",
    stats: Mapping[str, float] | None = None,
) -> Figure:
    """Measured against predicted (fit and leave-one-out) for one response."""
    fig = Figure(figsize=(4.6, 4.2))
    ax = fig.subplots()
    ax.scatter(measured, predicted, s=12, label="fit", alpha=0.8)
    if loo is not None:
        ax.scatter(measured, loo, s=10, marker="x", label="leave-one-out", alpha=0.7)
    lo = float(np.nanmin([np.nanmin(measured), np.nanmin(predicted)]))
    hi = float(np.nanmax([np.nanmax(measured), np.nanmax(predicted)]))
    ax.plot([lo, hi], [lo, hi], "k--", lw=1)
    ax.set_xlabel(f"measured {name} [{unit}]")
    ax.set_ylabel(f"predicted {name} [{unit}]")
    if stats:
        txt = "\n".join(f"{k} = {v:.4g}" for k, v in stats.items())
        ax.text(
            0.03,
            0.97,
            txt,
            transform=ax.transAxes,
            va="top",
            fontsize=8,
            bbox={"facecolor": "white", "alpha": 0.8},
        )
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    return fig


def fig_slices(
    predict: Callable[[pd.DataFrame], Mapping[str, np.ndarray]],
    optimum: Mapping[str, float],
    bounds: Mapping[str, tuple[float, float]],
    responses: Sequence[str],
    title: str = "",
    n: int = 41,
) -> Figure:
    """Response slices through the optimum: each response against each factor.

    Parameters
    ----------
    predict : callable
        ``predict(frame) -> {response: values}`` for a frame with the factor columns and the
        operating variables of ``optimum``.
    optimum : mapping
        The optimum (factor values and operating variables).
    bounds : mapping
        Factor -> (low, high).
    responses : sequence of str
        Rows of the grid.
    """
    factors = list(bounds)
    fig = Figure(figsize=(2.6 * len(factors) + 0.5, 2.0 * len(responses) + 0.8))
    axes = fig.subplots(len(responses), len(factors), squeeze=False, sharex="col")
    for j, f in enumerate(factors):
        lo, hi = bounds[f]
        xs = np.linspace(lo, hi, n)
        frame = pd.DataFrame({k: np.full(n, v) for k, v in optimum.items()})
        frame[f] = xs
        pred = predict(frame)
        for i, r in enumerate(responses):
            ax = axes[i][j]
            ax.plot(xs, np.asarray(pred[r]), lw=1.5)
            ax.axvline(optimum[f], color="tab:red", lw=1, ls="--")
            if i == len(responses) - 1:
                ax.set_xlabel(f)
            if j == 0:
                ax.set_ylabel(r, fontsize=8)
            ax.tick_params(labelsize=7)
    fig.suptitle(title or "Response slices through the optimum")
    fig.tight_layout()
    return fig


def fig_pareto(
    pareto: pd.DataFrame,
    x: str = "nox_g_h",
    y: str = "fuel_kg_h",
    group: str = "op_id",
    chosen: pd.DataFrame | None = None,
) -> Figure:
    """Pareto fronts (e.g. fuel against NOx) per operating point."""
    fig = Figure(figsize=(6, 4.5))
    ax = fig.subplots()
    for key, sub in pareto.groupby(group) if group in pareto else [("all", pareto)]:
        sub = sub.sort_values(x)
        ax.plot(sub[x], sub[y], marker="o", ms=3, lw=1, label=f"{group} {key}")
    if chosen is not None and len(chosen):
        ax.scatter(chosen[x], chosen[y], c="k", marker="*", s=60, zorder=5, label="chosen")
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("Pareto fronts")
    fig.tight_layout()
    return fig


def fig_map(label: Any, *, points: pd.DataFrame | None = None, factor: str | None = None) -> Figure:
    """A filled map as a heatmap (with the operating points) and a surface."""
    x = np.asarray(label.x.values)
    y = np.asarray(label.y.values)
    z = np.asarray(label.value)
    fig = Figure(figsize=(10, 4.2))
    ax1 = fig.add_subplot(1, 2, 1)
    mesh = ax1.pcolormesh(x, y, z, shading="gouraud", cmap="viridis")
    cs = ax1.contour(x, y, z, colors="white", linewidths=0.6)
    ax1.clabel(cs, fontsize=7)
    fig.colorbar(mesh, ax=ax1, label=label.unit)
    if points is not None and len(points):
        ax1.scatter(
            points["speed_rpm"],
            points["torque_nm"],
            c="red",
            s=18,
            marker="x",
            label="operating points",
        )
        ax1.legend(fontsize=7, loc="upper left")
    ax1.set_xlabel(f"{label.x.name or 'x'} [{label.x.unit}]")
    ax1.set_ylabel(f"{label.y.name or 'y'} [{label.y.unit}]")
    ax1.set_title(f"{label.name}" + (f" ({factor})" if factor else ""))
    ax2 = fig.add_subplot(1, 2, 2, projection="3d")
    xx, yy = np.meshgrid(x, y)
    ax2.plot_surface(xx, yy, z, cmap="viridis", linewidth=0.2, edgecolor="k")
    ax2.set_xlabel(label.x.unit)
    ax2.set_ylabel(label.y.unit)
    ax2.set_zlabel(label.unit)
    fig.tight_layout()
    return fig


def fig_validation(
    traces: Mapping[str, pd.DataFrame],
    channels: Sequence[str] = ("vehicle_kmh", "fuel_kg_h", "nox_g_h", "t_exh_c"),
) -> Figure:
    """Drive-cycle traces of several calibrations, one panel per channel."""
    chans = [c for c in channels if all(c in t for t in traces.values())]
    fig = Figure(figsize=(11, 1.9 * len(chans) + 0.6))
    axes = fig.subplots(len(chans), 1, sharex=True, squeeze=False)
    for name, tr in traces.items():
        for ax, c in zip(axes[:, 0], chans, strict=True):
            ax.plot(tr["time_s"], tr[c], lw=0.8, label=name)
            ax.set_ylabel(c, fontsize=8)
    axes[-1, 0].set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=8, loc="upper right")
    fig.suptitle("Drive-cycle validation")
    fig.tight_layout()
    return fig


@dataclass
class Report:
    """An HTML report under construction: sections of text, tables and figures."""

    title: str
    parts: list[str] = field(default_factory=list)
    figures: list[tuple[str, bytes]] = field(default_factory=list)

    def heading(self, text: str, level: int = 2) -> None:
        """Add a section heading."""
        self.parts.append(f"<h{level}>{html.escape(text)}</h{level}>")

    def paragraph(self, text: str) -> None:
        """Add a paragraph of plain text."""
        self.parts.append(f"<p>{html.escape(text)}</p>")

    def table(self, frame: pd.DataFrame, *, float_format: str = "{:.4g}") -> None:
        """Add a table."""
        self.parts.append(
            frame.to_html(
                index=False, border=0, classes="t", float_format=lambda v: float_format.format(v)
            )
        )

    def figure(self, name: str, fig: Figure, caption: str = "") -> None:
        """Add a figure (rendered to PNG, embedded and also written as ``name``.png)."""
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110, metadata=PNG_METADATA)
        if getattr(fig.canvas, "manager", None) is not None:  # a pyplot figure: release it
            import matplotlib.pyplot as plt

            plt.close(fig)
        data = buf.getvalue()
        self.figures.append((f"{name}.png", data))
        b64 = base64.b64encode(data).decode("ascii")
        cap = f"<figcaption>{html.escape(caption)}</figcaption>" if caption else ""
        self.parts.append(
            f'<figure><img alt="{html.escape(name)}" '
            f'src="data:image/png;base64,{b64}"/>{cap}</figure>'
        )

    def render(self) -> str:
        """The complete HTML document."""
        style = (
            "body{font-family:sans-serif;max-width:1150px;margin:2em auto;color:#222}"
            "table.t{border-collapse:collapse;font-size:13px}"
            "table.t td,table.t th{padding:3px 8px;border-bottom:1px solid #ddd}"
            "img{max-width:100%}figure{margin:1em 0}"
        )
        body = "\n".join(self.parts)
        return (
            f"<!DOCTYPE html>\n<html><head><meta charset='utf-8'>"
            f"<title>{html.escape(self.title)}</title><style>{style}</style></head>"
            f"<body><h1>{html.escape(self.title)}</h1>\n{body}\n</body></html>\n"
        )

    def write(self, out_dir: str | os.PathLike[str]) -> Path:
        """Write ``report.html`` and the PNG files into ``out_dir`` (atomically per file)."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        for fname, data in self.figures:
            atomic_write_bytes(out / fname, data, mode=0o644)
        target = out / "report.html"
        atomic_write_bytes(target, self.render().encode("utf-8"), mode=0o644)
        return target


# ---------------------------------------------------------------------------------------------
def build_report(
    store: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    result: str | os.PathLike[str] | None = None,
    validation: str | os.PathLike[str] | None = None,
    campaign: str | os.PathLike[str] | None = None,
    cycle: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Build the campaign report from a store, an optional result and validation directory.

    Parameters
    ----------
    store : path
        The bench store (SQLite).
    out_dir : path
        Where ``report.html`` and the PNG figures are written.
    result : path, optional
        Result directory of ``calibrate optimise`` (models, settings, Pareto fronts, maps).
    validation : path, optional
        Directory written by ``calibrate validate -o`` (cycle traces of both calibrations).
    campaign : path, optional
        Campaign file the result must belong to.
    cycle : path, optional
        ``cycle.json`` of a cycle calibration (targets, gate and validation rounds, the
        fuel-NOx trade-off).

    Returns
    -------
    dict
        ``path`` of the HTML file, the ``figures`` written and the ``sections`` present.

    Raises
    ------
    ConfigError
        A result directory of another campaign than the store's.
    """
    import json as _json

    from calibrate.fitting import load_store

    data = load_store(store)
    meta = data.meta
    name = str(meta.get("name") or "campaign")
    rep = Report(title=f"Calibration report: {name}")
    sections: list[str] = []
    meas = data.measurements
    factors = [f for f in (meta.get("factors") or []) if f in meas.columns]
    _campaign_section(rep, store, data, factors, sections)
    if result is not None:
        rdir = Path(result)
        doc = _result_doc(rdir, meta, name)
        _model_sections(rep, rdir, meas, factors, doc, sections)
        _map_sections(rep, rdir, doc, data.operating_points, sections)
    if validation is not None:
        _validation_section(rep, validation, sections)
    if cycle is not None and Path(cycle).is_file():
        _cycle_sections(rep, _json.loads(Path(cycle).read_text(encoding="utf-8")), sections)

    path = rep.write(out_dir)
    return {
        "path": str(path),
        "figures": [str(Path(out_dir) / f) for f, _ in rep.figures],
        "sections": sections,
    }


def _campaign_section(
    rep: Report,
    store: str | os.PathLike[str],
    data: Any,
    factors: list[str],
    sections: list[str],
) -> None:
    """The store's point counts, operating points and the design's projections."""
    from plant.signals import BY_NAME

    meta, meas = data.meta, data.measurements
    units = {f: BY_NAME[f].unit for f in factors if f in BY_NAME}
    counts = meas["status"].value_counts().to_dict() if "status" in meas else {}
    rep.heading("Campaign")
    rep.paragraph(
        f"Store {store}: "
        + ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
        + f" of {len(meas)} plan points; factors {', '.join(factors)}; campaign "
        f"file sha256 {str(meta.get('hash', ''))[:16]}."
    )
    if len(data.operating_points):
        rep.table(data.operating_points)
    if factors:
        rep.heading("Design")
        rep.figure(
            "design",
            fig_design(meas, factors, units),
            "Two-factor projections of the plan: measured, infeasible and unstable points.",
        )
        sections.append("design")


def _result_doc(rdir: Path, meta: Mapping[str, Any], name: str) -> dict[str, Any]:
    """``result.json`` of a result directory; :class:`ConfigError` if it is none or another
    campaign's than the store's (``meta``, campaign ``name``)."""
    import json as _json

    from plant.errors import ConfigError

    rfile = rdir / "result.json"
    if not rfile.is_file():
        raise ConfigError(f"{str(rdir)!r} is not a result directory (no result.json)")
    doc = _json.loads(rfile.read_text(encoding="utf-8"))
    if meta.get("hash") and doc.get("campaign_hash") and doc["campaign_hash"] != meta["hash"]:
        raise ConfigError(
            f"result {str(rdir)!r} belongs to another campaign "
            f"({doc.get('campaign')!r}) than the store ({name!r})"
        )
    return doc


def _validation_section(
    rep: Report, validation: str | os.PathLike[str], sections: list[str]
) -> None:
    """The drive-cycle validation written by ``calibrate validate -o``."""
    from calibrate.validation import load_report, summary_frame

    vrep = load_report(validation)
    rep.heading("Drive-cycle validation")
    rep.paragraph(f"{vrep.cycle} on {vrep.model}: the new calibration against the baseline.")
    rep.table(summary_frame(vrep))
    rep.figure(
        "validation",
        fig_validation({r.name: r.trace for r in vrep.runs}),
        "Cycle traces of both calibrations.",
    )
    sections.append("validation")


def _model_sections(
    rep: Report,
    rdir: Path,
    meas: pd.DataFrame,
    factors: list[str],
    doc: Mapping[str, Any],
    sections: list[str],
) -> None:
    """The models, optimum and Pareto sections of a result directory (when it has models)."""
    from calibrate.fitting import FittedSet

    mdir = rdir / "models"
    if not mdir.is_dir():
        return
    fitted = FittedSet.load(mdir)
    done = meas[meas["status"] == "done"].reset_index(drop=True) if "status" in meas else meas
    _fit_section(rep, fitted, done, factors)
    sections.append("models")
    pts = doc.get("points") or []
    if pts:
        _optimum_section(rep, fitted, pts, doc.get("totals") or {})
        sections.append("optimum")
    if _pareto_section(rep, rdir / "pareto.csv", pts):
        sections.append("pareto")


#: the columns of the model quality table
_QUALITY_COLUMNS = (
    "response",
    "model",
    "scope",
    "transform",
    "n",
    "rmse",
    "r2",
    "loo_rmse",
    "cv_rmse",
)


def _fit_section(rep: Report, fitted: Any, done: pd.DataFrame, factors: list[str]) -> None:
    """The models' quality table and measured against predicted per response."""
    from plant.signals import BY_NAME

    rep.heading("Models")
    rows = fitted.quality_table()
    rep.table(pd.DataFrame([{k: r.get(k) for k in _QUALITY_COLUMNS} for r in rows]))
    qual = {r["response"]: r for r in rows}
    for resp, fit in fitted.responses.items():
        if resp not in done:
            continue
        usable = done.dropna(subset=[resp, *factors])
        if usable.empty:
            continue
        pred = fitted.predict(usable, [resp])[resp].to_numpy()
        loo = _loo_aligned(fit, usable)
        q = qual.get(resp, {})
        stats = {k: q[k] for k in ("rmse", "loo_rmse", "r2") if q.get(k) is not None}
        unit = BY_NAME[resp].unit if resp in BY_NAME else ""
        rep.figure(
            f"fit_{resp}",
            fig_measured_vs_predicted(usable[resp].to_numpy(), pred, loo, resp, unit, stats),
            f"{resp}: measured against predicted ({fit.kind}, {fit.scope}); LOO RMSE "
            f"{q.get('loo_rmse', float('nan')):.4g}.",
        )


def _optimum_section(
    rep: Report, fitted: Any, pts: Sequence[Mapping[str, Any]], totals: Mapping[str, Any]
) -> None:
    """The optimum per operating point, the weighted totals and slices (first 8 points)."""
    rep.heading("Optimum")
    rep.table(
        pd.DataFrame(
            [
                {
                    "op_id": p["op_id"],
                    "speed_rpm": p["speed_rpm"],
                    "torque_nm": p["torque_nm"],
                    "weight": p["weight"],
                    **p["settings"],
                    **{k: v["mean"] for k, v in p["predicted"].items()},
                }
                for p in pts
            ]
        )
    )
    if totals:
        rep.paragraph(
            "Weighted cycle totals: "
            + ", ".join(f"{k} {v:.4g}" for k, v in totals.items() if v is not None)
        )
    responses = list(fitted.responses)

    def predict(frame: pd.DataFrame) -> dict[str, np.ndarray]:
        res = fitted.predict(frame, responses)
        return {r: res[r].to_numpy() for r in responses}

    for p in pts[: min(len(pts), 8)]:
        op_label = _op_label(p["op_id"])
        opt = {
            **p["settings"],
            "speed_rpm": p["speed_rpm"],
            "torque_nm": p["torque_nm"],
            "op_id": p["op_id"],
        }
        rep.figure(
            f"slices_op{op_label}",
            fig_slices(
                predict,
                opt,
                {f: fitted.factor_bounds[f] for f in fitted.factors},
                responses,
                title=f"Operating point {op_label}: {p['speed_rpm']:.0f} rpm, "
                f"{p['torque_nm']:.0f} Nm",
            ),
            "Response slices through the optimum (dashed).",
        )


def _pareto_section(rep: Report, pfile: Path, pts: Sequence[Mapping[str, Any]]) -> bool:
    """The fuel-NOx Pareto fronts with the optimum's choice; ``False`` when there are none."""
    if not (pfile.is_file() and pfile.stat().st_size > 1):  # no fronts traced: an empty file
        return False
    pareto = pd.read_csv(pfile)
    if not (len(pareto) and {"nox_g_h", "fuel_kg_h"} <= set(pareto.columns)):
        return False
    chosen = pd.DataFrame(
        [
            {
                "nox_g_h": p["predicted"]["nox_g_h"]["mean"],
                "fuel_kg_h": p["predicted"]["fuel_kg_h"]["mean"],
            }
            for p in pts
            if {"nox_g_h", "fuel_kg_h"} <= set(p["predicted"])
        ]
    )
    rep.heading("Pareto fronts")
    rep.figure(
        "pareto",
        fig_pareto(pareto, chosen=chosen),
        "Fuel against NOx per operating point (epsilon-constraint sweep); "
        "stars: the cycle optimum's choice.",
    )
    return True


def _op_label(op_id: Any) -> str:
    """``3`` for an operating point id of 3 or 3.0."""
    try:
        f = float(op_id)
    except (TypeError, ValueError):
        return str(op_id)
    return str(int(f)) if f.is_integer() else str(op_id)


def _loo_aligned(fit: Any, usable: pd.DataFrame) -> np.ndarray | None:
    """LOO predictions in the row order of ``usable``, when the models' data lines up."""
    try:
        if fit.scope == "global":
            loo = np.asarray(fit.models["global"].loo_predict(), dtype=float)
            return loo if len(loo) == len(usable) else None
        out = np.full(len(usable), np.nan)
        ops = usable["op_id"].to_numpy()
        for op, model in fit.models.items():
            rows = np.flatnonzero(ops == op)
            loo = np.asarray(model.loo_predict(), dtype=float)
            if len(loo) != len(rows):
                return None
            out[rows] = loo
        return out
    except (AttributeError, NotImplementedError, KeyError, ValueError):
        return None


def _map_sections(
    rep: Report, rdir: Path, doc: Mapping[str, Any], ops: pd.DataFrame, sections: list[str]
) -> None:
    cfile = rdir / "calibration.json"
    if not cfile.is_file():
        return
    from plant.ecu.formats import load_file

    cal = load_file(cfile)
    factor_of = {m["label"]: m.get("factor") for m in doc.get("maps", [])}
    maps = [lab for lab in cal if lab.kind == "map"]
    if not maps:
        return
    rep.heading("Maps")
    for lab in maps:
        rep.figure(
            f"map_{lab.name}",
            fig_map(lab, points=ops, factor=factor_of.get(lab.name)),
            f"{lab.name}: heatmap with the operating points, and surface.",
        )
    sections.append("maps")


def fig_tradeoff(doc: Mapping[str, Any]) -> Figure:
    """Cycle fuel against cycle NOx: the models' sweep, the start and the accepted calibration."""
    fig = Figure(figsize=(6.4, 4.4))
    ax = fig.add_subplot(1, 1, 1)
    tr = doc.get("tradeoff") or {}
    pts = [p for p in tr.get("points", []) if p.get("nox_mg_km") is not None]
    if pts:
        ax.plot(
            [p["nox_mg_km"] for p in pts],
            [p["fuel_l_100km"] for p in pts],
            "o-",
            color="tab:blue",
            label="models: least fuel at each NOx target",
        )
    cyc = tr.get("cycle")
    figs = (doc.get("cycles") or {}).get(cyc, {})
    if figs:
        new = "accepted calibration (driven)" if doc.get("accepted") else "rejected (driven)"
        for key, style, color, ms, label in (
            ("start", "s", "k", 9, "start calibration (driven)"),
            ("new", "*", "tab:red", 14, new),
        ):
            ax.plot(
                figs["nox_mg_km"][key],
                figs["fuel_l_100km"][key],
                style,
                color=color,
                ms=ms,
                label=label,
            )
    for ch in doc.get("checks", []):
        if ch["cycle"] == cyc and ch["figure"] == "nox_mg_km" and ch.get("max") is not None:
            ax.axvline(ch["max"], color="tab:red", ls="--", lw=1, label="NOx target")
    ax.set_xlabel(f"NOx on {cyc} [mg/km]")
    ax.set_ylabel(f"fuel on {cyc} [L/100 km]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _cycle_sections(rep: Report, doc: Mapping[str, Any], sections: list[str]) -> None:
    verdict = "accepted" if doc.get("accepted") else "REJECTED: no calibration exported"
    rep.heading("Cycle calibration")
    rep.paragraph(
        f"The calibration was {verdict} after {doc.get('gate_rounds')} gate round(s): every "
        "target below is measured by driving the cycle on the plant with the exported maps."
    )
    rows = [
        {
            "cycle": Path(str(c["cycle"])).stem,
            "figure": c["figure"],
            "start": c["start"],
            "new": c["measured"],
            "new / start": c.get("vs_start"),
            "target": c["max"] if c["max"] is not None else c["min"],
            "met": "yes" if c["met"] else "NO",
        }
        for c in doc.get("checks", [])
    ]
    if rows:
        rep.table(pd.DataFrame(rows))
    rounds = []
    for r in doc.get("rounds", []):
        row: dict[str, Any] = {"gate round": r["round"], "accepted": r["accepted"]}
        row.update({f"budget {k}": v for k, v in r.get("budgets", {}).items()})
        for c in r.get("checks", []):
            row[f"{Path(str(c['cycle'])).stem} {c['figure']} / start"] = c.get("vs_start")
        rounds.append(row)
    if rounds:
        rep.heading("Acceptance rounds", 3)
        rep.table(pd.DataFrame(rounds))
    val = []
    for r in doc.get("rounds", []):
        for v in r.get("validation", []):
            row = {"validation round": v["round"], "points used": v["points_used"]}
            row.update({f"predicted {k}": x for k, x in v.get("predicted", {}).items()})
            row.update({f"measured {k}": x for k, x in v.get("measured", {}).items()})
            row["violations"] = "; ".join(v.get("violations", [])) or "-"
            val.append(row)
    if val:
        rep.heading("Validation rounds on the bench", 3)
        rep.paragraph(
            "Each round measured the optimum settings at every operating point (weighted "
            "totals), added them to the data and refitted the models."
        )
        rep.table(pd.DataFrame(val))
    if doc.get("tradeoff"):
        rep.figure(
            "tradeoff",
            fig_tradeoff(doc),
            "Cycle-level trade-off: least fuel at each NOx target from the models (blue), the "
            "start and the accepted calibration as driven on the cycle.",
        )
    sections.append("cycle")
