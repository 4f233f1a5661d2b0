"""The gas turbine's experiments (reference §4): load profile, closed loop, figures.

``run_loop`` ticks the controller every T_s and advances the plant T_s between ticks. With
``delay_ticks=1`` the command reaches the plant one tick late (the HIL emulation of the
reference, the PC/104 <-> PC analogue round trip); the real HIL, with the controller in its
own process on the plant link, is :mod:`plant.gasturbine.hil`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant.gasturbine.controller import LOOP_NAMES, GtController, GtControllerSettings
from plant.gasturbine.plant import GasTurbineConfig, GasTurbinePlant

TRACE = (
    "time_s",
    "load_dem_mw",
    "n_gg_pct",
    "n_pt_pct",
    "fuel_cmd_kg_s",
    "fuel_kg_s",
    "vigv_deg",
    "tit_c",
    "egt_c",
    "power_mw",
    "active_loop",
    "ndot_gg_pct_s",
)
FUEL_D = 1.449
P_D_MW = 24.77


@dataclass(frozen=True)
class LoadProfile:
    """Load demand as (time_s, fraction of rated load) breakpoints, linear in between."""

    points: tuple[tuple[float, float], ...]
    t_end_s: float
    steps: tuple[float, ...] = ()

    def load_mw(self, t: float) -> float:
        """Demand at time ``t`` (MW)."""
        xs = [p[0] for p in self.points]
        ys = [p[1] for p in self.points]
        return float(np.interp(t, xs, ys)) * P_D_MW


#: Reference E2: 50 % to 20 s, 1 s ramps to 75 % at 20 s, 100 % at 40 s, back to 50 % at 60 s.
LOAD_STEPS = LoadProfile(
    points=(
        (0.0, 0.5),
        (20.0, 0.5),
        (21.0, 0.75),
        (40.0, 0.75),
        (41.0, 1.0),
        (60.0, 1.0),
        (61.0, 0.5),
        (90.0, 0.5),
    ),
    t_end_s=90.0,
    steps=(20.0, 40.0, 60.0),
)


def run_loop(
    profile: LoadProfile,
    *,
    settings: GtControllerSettings | None = None,
    config: GasTurbineConfig | None = None,
    delay_ticks: int = 1,
) -> dict[str, np.ndarray]:
    """Closed loop controller + engine over ``profile``; a trace per controller tick."""
    cs = settings or GtControllerSettings()
    plant = GasTurbinePlant(config)
    ctl = GtController(cs)
    st = plant.trim(profile.load_mw(0.0), n_pt_rpm=cs.n_pt_d_rpm)
    y = plant.reset(st)
    ctl.reset(y["fuel_kg_s"], y["n_gg_rpm"], y["n_pt_rpm"])
    ts = cs.period_s
    n_ticks = math.floor(profile.t_end_s / ts + 1e-9)
    pending = [(y["fuel_kg_s"], y["vigv_deg"])] * delay_ticks
    rows = np.zeros((n_ticks + 1, len(TRACE)))
    for k in range(n_ticks + 1):
        t = k * ts
        cmd = ctl.tick(y["n_gg_rpm"], y["n_pt_rpm"], tit_c=y["tit_c"])
        pending.append(cmd)
        cmd = pending.pop(0)
        rows[k] = (
            t,
            profile.load_mw(t),
            100.0 * y["n_gg_rpm"] / cs.n_gg_d_rpm,
            100.0 * y["n_pt_rpm"] / cs.n_pt_d_rpm,
            cmd[0],
            y["fuel_kg_s"],
            y["vigv_deg"],
            y["tit_c"],
            y["egt_c"],
            y["power_mw"],
            ctl.active_loop,
            y["ndot_gg_pct_s"],
        )
        if k == n_ticks:
            break
        y = plant.step(
            ts,
            {"fuel_cmd_kg_s": cmd[0], "vigv_cmd_deg": cmd[1], "load_mw": profile.load_mw(t + ts)},
        )
    return {name: rows[:, i] for i, name in enumerate(TRACE)}


def residual_pp(t: np.ndarray, v: np.ndarray, t0: float, span: float = 12.0) -> float:
    """Peak-to-peak of ``v`` minus its centred 1 s moving average over ``[t0, t0 + span]``."""
    ts = float(t[1] - t[0])
    w = max(3, round(1.0 / ts) | 1)
    kernel = np.ones(w) / w
    ma = np.convolve(v, kernel, mode="same")
    half = w // 2
    sel = (t >= t0) & (t <= t0 + span)
    sel[:half] = False
    sel[len(sel) - half :] = False
    r = v[sel] - ma[sel]
    return float(r.max() - r.min()) if r.size else math.nan


def reversals(v: np.ndarray) -> int:
    """Number of sign changes of the increments of ``v`` (zero increments skipped)."""
    d = np.diff(v)
    s = np.sign(d[np.abs(d) > 1e-9])
    return int(np.sum(s[1:] != s[:-1]))


def _settling(t: np.ndarray, npt: np.ndarray, t0: float, t1: float, tol: float = 0.5) -> float:
    sel = (t >= t0) & (t < t1)
    out = np.abs(npt[sel] - 100.0) > tol
    idx = np.flatnonzero(out)
    return float(t[sel][idx[-1]] - t0 + (t[1] - t[0])) if idx.size else 0.0


def load_step_figures(tr: dict[str, np.ndarray], profile: LoadProfile) -> dict[str, float]:
    """Checkpoint figures of reference E2 and E4 (limits, settling, oscillation metrics)."""
    t, npt, ngg = tr["time_s"], tr["n_pt_pct"], tr["n_gg_pct"]
    fuel = tr["fuel_cmd_kg_s"]
    s1, s2, s3 = profile.steps
    ends = (s2, s3, profile.t_end_s)
    ndot = np.diff(ngg) / np.diff(t)
    fig: dict[str, float] = {
        "npt_min_step1": float(npt[(t >= s1) & (t < s2)].min() / 100),
        "npt_min_step2": float(npt[(t >= s2) & (t < s3)].min() / 100),
        "npt_max_drop": float(npt[t >= s3].max() / 100),
        "ngg_max": float(ngg.max() / 100),
        "tit_peak_c": float(tr["tit_c"].max()),
        "egt_peak_c": float(tr["egt_c"].max()),
        "fuel_min_kg_s": float(fuel.min()),
        "ndot_gg_min_pct_s": float(ndot.min()),
        "ndot_gg_max_pct_s": float(ndot.max()),
        "steady_error_pct": float(abs(np.mean(npt[t >= profile.t_end_s - 5.0]) - 100.0)),
        "af_step1_pct": residual_pp(t, fuel, s1) / FUEL_D * 100,
        "af_drop_pct": residual_pp(t, fuel, s3) / FUEL_D * 100,
        "fuel_reversals_20_40": float(reversals(fuel[(t >= s1) & (t < s2)])),
        "npt_residual_pp_pct": residual_pp(t, npt, s1),
    }
    for i, (a, b) in enumerate(zip((s1, s2, s3), ends, strict=True), start=1):
        fig[f"settling_{i}_s"] = _settling(t, npt, a, b)
    for i, a in enumerate((s1, s2), start=1):
        base = ngg[np.argmin(np.abs(t - a))]
        fig[f"ngg_response_{i}_s"] = _first_after(t, ngg >= base + 0.1, a) - a
    for j, name in enumerate(LOOP_NAMES[:5]):
        fig[f"share_{name}"] = float(np.mean(tr["active_loop"] == j))
    return fig


def _first_after(t: np.ndarray, mask: np.ndarray, t0: float) -> float:
    idx = np.flatnonzero(mask & (t >= t0))
    return float(t[idx[0]]) if idx.size else math.nan


def sustained_oscillation(tr: dict[str, np.ndarray], t0: float, t1: float) -> bool:
    """The reference's flag: fuel total variation over ``[t0, t1]`` > 10x its net change."""
    t = tr["time_s"]
    f = tr["fuel_cmd_kg_s"][(t >= t0) & (t <= t1)]
    tv = float(np.sum(np.abs(np.diff(f))))
    net = abs(float(f[-1] - f[0]))
    return tv > 10.0 * max(net, 1e-6)


def compare(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, float]:
    """SIL-vs-HIL differences (reference E3): speeds in %, fuel in % of design."""
    k = min(len(a["time_s"]), len(b["time_s"]))
    out: dict[str, float] = {}
    for key, scale, label in (
        ("n_gg_pct", 1.0, "ngg_pct"),
        ("n_pt_pct", 1.0, "npt_pct"),
        ("fuel_kg_s", FUEL_D / 100.0, "fuel_pct"),
    ):
        d = (a[key][:k] - b[key][:k]) / scale
        out[f"{label}_max"] = float(np.max(np.abs(d)))
        out[f"{label}_rms"] = float(np.sqrt(np.mean(d * d)))
    return out
