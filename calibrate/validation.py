"""Validation of a calibration on a drive cycle, side by side with a baseline.

:func:`validate` drives a shipped cycle (``wltc3b`` or ``nedc``) with the plant's driver, once
with the new calibration and once with the baseline (another calibration file, or the plant's
shipped baseline calibration), and compares the cycle results: fuel (L/100 km, CO2 g/km), NOx
and soot (mg/km), the maximum exhaust temperature, and the limit exceedances: for every limit
level, the time the trace spends beyond it, how often it goes beyond, and the worst value.

Limits are the plant's own (from the engine preset: exhaust temperature, peak cylinder
pressure, turbocharger speed, smoke lambda) and, when a campaign is given, the campaign's
``[[limits]]`` levels (warn / soft / hard, high and low). Time beyond is counted from the
recorded trace (10 Hz), without the persistence a bench monitor applies before it trips, so
a short excursion counts too.
"""

from __future__ import annotations

import gzip
import io
import json
import logging
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from calibrate.outputs import PNG_METADATA
from plant.errors import ConfigError
from plant.fileio import atomic_write_bytes

log = logging.getLogger(__name__)

__all__ = [
    "CYCLES",
    "Exceedance",
    "LimitLevel",
    "RunResult",
    "ValidationReport",
    "campaign_limits",
    "exceedances",
    "load_report",
    "plant_limits",
    "plot_traces",
    "validate",
]

#: Cycles a calibration can be validated on.
CYCLES: tuple[str, ...] = ("wltc3b", "nedc")

#: Summary quantities compared (key, label, unit).
METRICS: tuple[tuple[str, str, str], ...] = (
    ("fuel_l_100km", "fuel", "L/100 km"),
    ("co2_g_km", "CO2", "g/km"),
    ("nox_mg_km", "NOx", "mg/km"),
    ("soot_mg_km", "soot", "mg/km"),
    ("t_exh_max_c", "max exhaust temperature", "degC"),
    ("tracking", "speed tracking", "share"),
)


@dataclass(frozen=True)
class LimitLevel:
    """One limit level on one trace channel.

    Attributes
    ----------
    signal : str
        Trace column.
    level : str
        ``warn``, ``soft``, ``hard`` (campaign) or ``plant`` (the engine preset's limit).
    side : {"high", "low"}
        ``high``: beyond means above the threshold; ``low``: below.
    threshold : float
        The level.
    source : str
        ``"plant"`` or ``"campaign"``.
    """

    signal: str
    level: str
    side: str
    threshold: float
    source: str = "plant"

    @property
    def key(self) -> str:
        """``signal:level_side``, e.g. ``t_exh_c:hard_high``."""
        return f"{self.signal}:{self.level}_{self.side}"


@dataclass(frozen=True)
class Exceedance:
    """How a trace exceeds one limit level.

    Attributes
    ----------
    limit : LimitLevel
        The level.
    time_s : float
        Total time beyond the level.
    episodes : int
        Number of separate excursions.
    worst : float
        The most extreme value of the channel over the cycle (maximum for a high limit,
        minimum for a low one), beyond the level or not.
    first_s : float or None
        Time of the first excursion (None when there is none).
    """

    limit: LimitLevel
    time_s: float
    episodes: int
    worst: float
    first_s: float | None

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (for JSON)."""
        d = asdict(self.limit)
        d.update(
            key=self.limit.key,
            time_s=self.time_s,
            episodes=self.episodes,
            worst=self.worst,
            first_s=self.first_s,
        )
        return d


@dataclass
class RunResult:
    """The cycle run of one calibration."""

    name: str
    source: str
    summary: dict[str, float]
    exceedances: list[Exceedance]
    trace: pd.DataFrame

    def as_dict(self) -> dict[str, Any]:
        """Plain dict without the trace (for JSON)."""
        return {
            "name": self.name,
            "source": self.source,
            "summary": {k: float(v) for k, v in self.summary.items()},
            "exceedances": [e.as_dict() for e in self.exceedances],
        }


@dataclass
class ValidationReport:
    """Result of :func:`validate`: the runs, in order (new first, then the baseline)."""

    cycle: str
    model: str
    runs: list[RunResult]
    limits: list[LimitLevel] = field(default_factory=list)

    def run(self, name: str) -> RunResult:
        """The run called ``name`` (``"new"`` or ``"baseline"``)."""
        for r in self.runs:
            if r.name == name:
                return r
        raise KeyError(f"no run {name!r}; runs: {', '.join(r.name for r in self.runs)}")

    def deltas(self) -> dict[str, dict[str, float]]:
        """New minus baseline for every metric: ``{key: {"abs": .., "rel_pct": ..}}``."""
        if len(self.runs) < 2:
            return {}
        new, base = self.runs[0].summary, self.runs[1].summary
        out = {}
        for key, _, _ in METRICS:
            if key in new and key in base:
                a, b = float(new[key]), float(base[key])
                out[key] = {
                    "abs": a - b,
                    "rel_pct": (a - b) / abs(b) * 100.0 if b else float("nan"),
                }
        return out

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (for ``--json``); NaN becomes None."""
        from calibrate.jsonio import to_jsonable

        return to_jsonable(
            {
                "cycle": self.cycle,
                "model": self.model,
                "runs": [r.as_dict() for r in self.runs],
                "deltas": self.deltas(),
                "limits": [asdict(li) | {"key": li.key} for li in self.limits],
            }
        )

    def save(self, out_dir: str | os.PathLike[str]) -> list[Path]:
        """Write ``validation.json`` (:meth:`as_dict`) and ``traces.csv.gz`` (every run's trace,
        a ``run`` column first) into ``out_dir``, atomically; :func:`load_report` reads them."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        doc = json.dumps(self.as_dict(), indent=1, allow_nan=False).encode("utf-8")
        frames = [r.trace.assign(run=r.name)[["run", *r.trace.columns]] for r in self.runs]
        buf = io.BytesIO()
        with gzip.GzipFile(fileobj=buf, mode="wb", mtime=0) as gz:
            gz.write(pd.concat(frames, ignore_index=True).to_csv(index=False).encode("utf-8"))
        return [
            _write_bytes(out / "validation.json", doc),
            _write_bytes(out / "traces.csv.gz", buf.getvalue()),
        ]

    def table(self) -> str:
        """The comparison as a text table."""
        names = [r.name for r in self.runs]
        w = max(14, *(len(n) + 2 for n in names))
        lines = [
            f"{self.cycle} on {self.model}",
            f"{'':32s}"
            + "".join(f"{n:>{w}s}" for n in names)
            + (f"{'change':>12s}" if len(names) > 1 else ""),
        ]
        deltas = self.deltas()
        for key, label, unit in METRICS:
            vals = [r.summary.get(key, float("nan")) for r in self.runs]
            row = f"{label + ' [' + unit + ']':32s}" + "".join(f"{v:>{w}.4g}" for v in vals)
            if key in deltas:
                rel = deltas[key]["rel_pct"]
                row += f"{rel:>+11.1f}%" if math.isfinite(rel) else f"{'':>12s}"
            lines.append(row)
        lines.append("limit exceedances (time beyond [s] / excursions)")
        for i, lim in enumerate(self.limits):
            cells = []
            for r in self.runs:
                e = r.exceedances[i]
                cells.append(f"{e.time_s:.1f} / {e.episodes}")
            desc = (
                f"  {lim.signal} {'>' if lim.side == 'high' else '<'} {lim.threshold:g} "
                f"({lim.level})"
            )
            lines.append(f"{desc:32s}" + "".join(f"{c:>{w}s}" for c in cells))
        return "\n".join(lines)


def plant_limits(model: str) -> list[LimitLevel]:
    """The engine preset's own limits as trace limit levels.

    Exhaust temperature above ``t_exh_max_c``, peak cylinder pressure above ``pcp_max``,
    turbocharger speed above ``turbo_krpm_max`` and lambda below ``lambda_min`` (smoke).
    """
    from plant.models import engine as eng

    if model not in eng.PRESET_NAMES:
        from plant.errors import UnknownNameError

        raise UnknownNameError("engine model preset", str(model), eng.PRESET_NAMES)
    p = eng.preset(model)
    idx = eng.PARAM_INDEX
    return [
        LimitLevel("t_exh_c", "plant", "high", float(p[idx["t_exh_max_c"]])),
        LimitLevel("pcp_bar", "plant", "high", float(p[idx["pcp_max"]])),
        LimitLevel("turbo_krpm", "plant", "high", float(p[idx["turbo_krpm_max"]])),
        LimitLevel("lambda", "plant", "low", float(p[idx["lambda_min"]])),
    ]


def campaign_limits(limits: Iterable[Any]) -> list[LimitLevel]:
    """Campaign ``[[limits]]`` sections as limit levels (one per level and side)."""
    out = []
    for lim in limits:
        for level in ("warn", "soft", "hard"):
            for side in ("high", "low"):
                value = getattr(lim, f"{level}_{side}", None)
                if value is not None:
                    out.append(LimitLevel(lim.signal, level, side, float(value), "campaign"))
    return out


def exceedances(trace: pd.DataFrame, limits: Sequence[LimitLevel]) -> list[Exceedance]:
    """Time beyond, excursions and worst value of ``trace`` for every limit level.

    Each sample stands for the interval to the next one (the last for the median interval).

    Raises
    ------
    ConfigError
        A limit names a channel the trace does not have.
    """
    if "time_s" not in trace:
        raise ConfigError("trace has no time_s column")
    t = trace["time_s"].to_numpy(dtype=float)
    if t.size == 0:
        return [Exceedance(li, 0.0, 0, float("nan"), None) for li in limits]
    dt = np.diff(t)
    step = float(np.median(dt)) if dt.size else 0.0
    weights = np.append(dt, step)
    out = []
    for li in limits:
        if li.signal not in trace:
            raise ConfigError(
                f"limit on {li.signal!r}: the cycle trace has no such channel; "
                f"channels: {', '.join(c for c in trace.columns if c != 'time_s')}",
                key=li.signal,
            )
        v = trace[li.signal].to_numpy(dtype=float)
        beyond = v > li.threshold if li.side == "high" else v < li.threshold
        starts = np.flatnonzero(beyond & ~np.concatenate(([False], beyond[:-1])))
        worst = float(np.nanmax(v) if li.side == "high" else np.nanmin(v))
        out.append(
            Exceedance(
                li,
                float(np.sum(weights[beyond])),
                int(starts.size),
                worst,
                float(t[starts[0]]) if starts.size else None,
            )
        )
    return out


def _load_calibration(cal: Any, what: str) -> tuple[Any, str]:
    from plant.ecu.caldata import CalibrationData
    from plant.ecu.formats import load_file

    if cal is None:
        return None, "plant baseline"
    if isinstance(cal, CalibrationData):
        return cal, "CalibrationData"
    if isinstance(cal, str | os.PathLike):
        path = Path(cal)
        if not path.is_file():
            raise FileNotFoundError(f"{what} calibration {str(path)!r} does not exist")
        return load_file(path), str(path)
    return cal, type(cal).__name__


def validate(
    calibration: Any,
    *,
    baseline: Any = None,
    cycle: str = "wltc3b",
    model: str = "pc-2.0",
    limits: Iterable[Any] = (),
    seed: int = 0,
    simulate: Callable[..., Any] | None = None,
) -> ValidationReport:
    """Run ``cycle`` with the new calibration and with the baseline; compare them.

    Parameters
    ----------
    calibration : CalibrationData, path or EcuCalibration
        The new calibration. A :class:`~plant.ecu.caldata.CalibrationData` or file may hold
        only some labels (the optimised maps); the others come from the plant baseline.
    baseline : CalibrationData, path, EcuCalibration or None
        The calibration to compare with; None = the plant's shipped baseline calibration.
    cycle : {"wltc3b", "nedc"}
        Drive cycle.
    model : str
        Engine preset.
    limits : iterable of campaign Limit
        Campaign ``[[limits]]`` sections checked besides the plant limits.
    seed : int
        Seed passed to the simulation.
    simulate : callable, optional
        ``simulate(cycle, model, calibration=..., seed=...)`` returning an object with
        ``.trace`` and ``.summary`` (default :func:`plant.simulation.simulate_cycle`).

    Returns
    -------
    ValidationReport

    Raises
    ------
    UnknownNameError
        Unknown cycle or model.
    FileNotFoundError
        A calibration file that does not exist.
    ConfigError, FormatError
        A calibration the ECU refuses (missing label, bad axes) or a malformed file.
    """

    from plant.cycles import check_cycle_name

    check_cycle_name(cycle, "drive cycle")
    levels = plant_limits(model) + campaign_limits(limits)
    if simulate is None:
        from plant.simulation import simulate_cycle as simulate
    runs = []
    for name, cal in (("new", calibration), ("baseline", baseline)):
        loaded, source = _load_calibration(cal, name)
        if name == "new" and loaded is None:
            raise ConfigError("no new calibration given", key="--cal")
        log.info("validating %s calibration (%s) on %s", name, source, cycle)
        res = simulate(cycle, model, calibration=loaded, seed=seed)
        runs.append(
            RunResult(name, source, dict(res.summary), exceedances(res.trace, levels), res.trace)
        )
    return ValidationReport(cycle, model, runs, levels)


# ------------------------------------------------------------------------------------ plots
_PANELS = (
    ("vehicle_kmh", "vehicle speed [km/h]"),
    ("speed_rpm", "engine speed [rpm]"),
    ("torque_nm", "torque [Nm]"),
    ("fuel_kg_h", "fuel [kg/h]"),
    ("nox_g_h", "NOx [g/h]"),
    ("soot_g_h", "soot [g/h]"),
    ("t_exh_c", "T exh [degC]"),
    ("lambda", "lambda [-]"),
)


def plot_traces(report: ValidationReport, out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write PNG figures of the validation into ``out_dir`` (created if needed).

    ``traces.png``: the channels of every run over time, with the plant/campaign limits as
    dashed lines; ``summary.png``: the cycle metrics of every run as bars, relative to the
    baseline. Files are written atomically.

    Returns
    -------
    list of Path
        The files written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    panels = [(c, lab) for c, lab in _PANELS if all(c in r.trace for r in report.runs)]
    fig = Figure(figsize=(11, 1.7 * len(panels) + 0.8))
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    colours = ("tab:blue", "tab:orange", "tab:green")
    for ax, (chan, lab) in zip(axes, panels, strict=True):
        if chan == "vehicle_kmh" and "speed_demand_kmh" in report.runs[0].trace:
            tr = report.runs[0].trace
            ax.plot(
                tr["time_s"], tr["speed_demand_kmh"], color="0.6", lw=0.8, ls=":", label="cycle"
            )
        for r, col in zip(report.runs, colours, strict=False):
            ax.plot(r.trace["time_s"], r.trace[chan], lw=0.7, color=col, label=r.name)
        for li in report.limits:
            if li.signal == chan:
                ax.axhline(li.threshold, color="tab:red", lw=0.8, ls="--")
                ax.annotate(
                    f"{li.level} {li.threshold:g}",
                    (0.005, li.threshold),
                    xycoords=("axes fraction", "data"),
                    fontsize=7,
                    color="tab:red",
                    va="bottom",
                )
        ax.set_ylabel(lab, fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0].legend(fontsize=7, loc="upper right", ncol=3)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"{report.cycle} on {report.model}: drive-cycle validation")
    fig.tight_layout()
    written = [_save(fig, out / "traces.png")]

    fig2 = Figure(figsize=(9, 3.8))
    FigureCanvasAgg(fig2)
    ax = fig2.subplots()
    keys = [
        (k, lab, u)
        for k, lab, u in METRICS
        if k != "tracking" and all(k in r.summary for r in report.runs)
    ]
    base = report.runs[-1].summary
    width = 0.8 / len(report.runs)
    for i, (r, col) in enumerate(zip(report.runs, colours, strict=False)):
        rel = [
            100.0 * float(r.summary[k]) / float(base[k]) if base[k] else float("nan")
            for k, _, _ in keys
        ]
        xs = np.arange(len(keys)) + (i - (len(report.runs) - 1) / 2) * width
        bars = ax.bar(xs, rel, width, color=col, label=r.name)
        for b, (k, _, _) in zip(bars, keys, strict=True):
            ax.annotate(
                f"{float(r.summary[k]):.3g}",
                (b.get_x() + b.get_width() / 2, b.get_height()),
                ha="center",
                va="bottom",
                fontsize=7,
            )
    ax.set_xticks(np.arange(len(keys)), [f"{lab}\n[{u}]" for _, lab, u in keys], fontsize=8)
    ax.set_ylabel(f"% of {report.runs[-1].name}")
    ax.axhline(100.0, color="0.5", lw=0.8)
    ax.legend(fontsize=8)
    fig2.suptitle(f"{report.cycle}: cycle results")
    fig2.tight_layout()
    written.append(_save(fig2, out / "summary.png"))
    return written


def load_report(out_dir: str | os.PathLike[str]) -> ValidationReport:
    """Read a report written by :meth:`ValidationReport.save`.

    Raises
    ------
    FileNotFoundError
        ``validation.json`` or ``traces.csv.gz`` is missing.
    FormatError
        The files are not a saved validation.
    """
    from plant.errors import FormatError

    d = Path(out_dir)
    path = d / "validation.json"
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        traces = pd.read_csv(d / "traces.csv.gz")
        limits = [
            LimitLevel(
                li["signal"],
                li["level"],
                li["side"],
                float(li["threshold"]),
                li.get("source", "plant"),
            )
            for li in doc["limits"]
        ]
        runs = []
        for r in doc["runs"]:
            tr = traces[traces["run"] == r["name"]].drop(columns="run").reset_index(drop=True)
            exc = [
                Exceedance(
                    li,
                    float(e["time_s"]),
                    int(e["episodes"]),
                    float("nan") if e["worst"] is None else float(e["worst"]),
                    e["first_s"],
                )
                for li, e in zip(limits, r["exceedances"], strict=True)
            ]
            summary = {k: float("nan") if v is None else float(v) for k, v in r["summary"].items()}
            runs.append(RunResult(r["name"], r["source"], summary, exc, tr))
        return ValidationReport(doc["cycle"], doc["model"], runs, limits)
    except (KeyError, TypeError, ValueError) as exc:
        raise FormatError(
            f"not a saved validation ({type(exc).__name__}: {exc})", path=str(path)
        ) from None


def _write_bytes(path: Path, data: bytes) -> Path:
    return atomic_write_bytes(path, data, mode=0o644)


def _save(fig: Any, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, metadata=PNG_METADATA)
    return atomic_write_bytes(path, buf.getvalue(), mode=0o644)


def summary_frame(report: ValidationReport) -> pd.DataFrame:
    """The metrics of every run as a DataFrame (rows: metrics; columns: runs)."""
    data: Mapping[str, list[float]] = {
        r.name: [float(r.summary.get(k, float("nan"))) for k, _, _ in METRICS] for r in report.runs
    }
    return pd.DataFrame(data, index=[f"{lab} [{u}]" for _, lab, u in METRICS])
