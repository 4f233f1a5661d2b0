"""The turbojet's experiments (reference §4): profiles, the closed loop, checkpoint figures.

``run_loop`` ticks the ECU every T_s and advances the plant T_s between ticks (56 RK4
substeps of 1 ms): the model-in-the-loop. With ``HilEmulation`` it adds what the rig's I/O
boundary adds (one-tick command delay, 12-bit quantisation of the sensed and commanded
values, a slower servo): reference E4's emulated HIL. The real HIL, with the ECU in its own
process on the plant link, is :mod:`plant.turbojet.hil`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from plant.turbojet import model as m
from plant.turbojet.ecu import LOOP_NAMES, TurbojetEcu, TurbojetEcuSettings
from plant.turbojet.plant import TurbojetConfig, TurbojetPlant

TRACE = (
    "time_s",
    "pla_deg",
    "altitude_m",
    "mach",
    "tas_m_s",
    "gamma_deg",
    "n_pct",
    "n_rpm",
    "cpr",
    "cpr_dem",
    "tit_c",
    "thrust_kn",
    "fuel_cmd_kg_s",
    "fuel_kg_s",
    "servo_pct",
    "pump_rpm",
    "active_loop",
    "ndot_pct_s",
    "surge_flag",
)


@dataclass(frozen=True)
class FlightProfile:
    """Scripted flight manoeuvre (reference E3): airspeed, flight-path angle and power lever.

    Each of ``tas``, ``gamma`` and ``pla`` is a sequence of (time_s, value) breakpoints,
    linear in between and held outside; altitude is ``alt0 + integral(V sin(gamma))``.
    """

    tas: tuple[tuple[float, float], ...]
    gamma: tuple[tuple[float, float], ...]
    pla: tuple[tuple[float, float], ...]
    alt0_m: float
    t_end_s: float

    def sample(self, dt: float = 0.01) -> dict[str, np.ndarray]:
        """Profile on a fine grid, altitude integrated (trapezoid)."""
        t = np.arange(0.0, self.t_end_s + dt / 2, dt)
        v = _pwl(self.tas, t)
        g = _pwl(self.gamma, t)
        climb = v * np.sin(np.radians(g))
        alt = self.alt0_m + np.concatenate(([0.0], np.cumsum(0.5 * (climb[1:] + climb[:-1]) * dt)))
        t0 = np.array([m.isa(a, 0.0)[0] for a in alt])
        mach = v / np.sqrt(m.GAMMA_C * m.R_GAS * t0)
        return {"t": t, "tas": v, "gamma": g, "alt": alt, "mach": mach, "pla": _pwl(self.pla, t)}


def _pwl(points: tuple[tuple[float, float], ...], t: np.ndarray) -> np.ndarray:
    xs = [p[0] for p in points]
    ys = [p[1] for p in points]
    return np.interp(t, xs, ys)


#: The flight manoeuvre of reference E3 (trim at 3 km, 210 m/s; 10 deg climb 10-80 s).
FLIGHT_MANOEUVRE = FlightProfile(
    tas=((0.0, 210.0), (10.0, 210.0), (80.0, 178.0), (120.0, 195.0)),
    gamma=((0.0, 0.0), (10.0, 0.0), (10.001, 10.0), (80.0, 10.0), (80.001, 0.0)),
    pla=((0.0, 45.0), (10.0, 45.0), (10.5, 70.0), (80.0, 70.0), (80.5, 50.0)),
    alt0_m=3000.0,
    t_end_s=120.0,
)
#: SLS power-lever step 0 -> 70 deg at 2 s, back at 14 s (reference E2).
SLS_PLA_STEP = FlightProfile(
    tas=((0.0, 0.0),),
    gamma=((0.0, 0.0),),
    pla=((0.0, 0.0), (2.0, 0.0), (2.0001, 70.0), (14.0, 70.0), (14.0001, 0.0)),
    alt0_m=0.0,
    t_end_s=24.0,
)


@dataclass(frozen=True)
class HilEmulation:
    """What the rig's I/O boundary adds (reference E4)."""

    delay_ticks: int = 1
    bits: int = 12
    tau_servo_s: float = 0.08

    def quantise(self, value: float, full_scale: float) -> float:
        """Round to the ADC/DAC grid of ``bits`` over 0 .. full_scale."""
        lsb = full_scale / (2**self.bits - 1)
        return round(min(max(value, 0.0), full_scale) / lsb) * lsb


def run_loop(
    profile: FlightProfile,
    *,
    ecu_settings: TurbojetEcuSettings | None = None,
    config: TurbojetConfig | None = None,
    hil: HilEmulation | None = None,
    pump_const: bool = False,
    step_hook: Callable[[float, dict[str, float]], None] | None = None,
) -> dict[str, np.ndarray]:
    """Closed loop ECU + engine + FCU over ``profile``; a trace per ECU tick."""
    es = ecu_settings or TurbojetEcuSettings()
    cfg = config or TurbojetConfig()
    if hil is not None:
        cfg = TurbojetConfig(cfg.step_s, cfg.paper_step, hil.tau_servo_s, cfg.overrides)
    plant = TurbojetPlant(cfg)
    ecu = TurbojetEcu(es)
    prof = profile.sample()
    ts = es.period_s
    n_ticks = round(profile.t_end_s / ts)

    def at(key: str, t: float) -> float:
        return float(np.interp(t, prof["t"], prof[key]))

    pla0 = at("pla", 0.0)
    st = plant.trim(
        cpr=ecu.demand(pla0),
        altitude_m=at("alt", 0.0),
        mach=at("mach", 0.0),
        pump_const=pump_const,
    )
    y = plant.reset(st)
    ecu.reset(st.fuel_cmd_kg_s, y["n_rpm"], y["cpr"], pla0)
    pending = [st.fuel_cmd_kg_s] * (hil.delay_ticks if hil else 0)
    rows = np.zeros((n_ticks + 1, len(TRACE)))
    cmd = st.fuel_cmd_kg_s
    for k in range(n_ticks + 1):
        t = k * ts
        pla = at("pla", t)
        n_meas, cpr_meas = y["n_rpm"], y["cpr"]
        if hil is not None:
            n_meas = hil.quantise(n_meas / es.n_design_rpm, 1.2) * es.n_design_rpm
            cpr_meas = hil.quantise(cpr_meas, 5.0)
        cmd = ecu.tick(n_meas, cpr_meas, pla)
        if hil is not None:
            cmd = hil.quantise(cmd, es.fuel_max)
            pending.append(cmd)
            cmd = pending.pop(0)
        rows[k] = (
            t,
            pla,
            at("alt", t),
            at("mach", t),
            at("tas", t),
            at("gamma", t),
            y["n_pct"],
            y["n_rpm"],
            y["cpr"],
            ecu.cpr_dem,
            y["tit_c"],
            y["thrust_kn"],
            cmd,
            y["fuel_kg_s"],
            y["servo_pct"],
            y["pump_rpm"],
            ecu.active_loop,
            y["ndot_pct_s"],
            y["surge_flag"],
        )
        if step_hook is not None:
            step_hook(t, y)
        if k == n_ticks:
            break
        tn = t + ts
        y = plant.step(
            ts,
            {"fuel_cmd_kg_s": cmd, "altitude_m": at("alt", tn), "mach": at("mach", tn)},
        )
    return {name: rows[:, i] for i, name in enumerate(TRACE)}


def loop_share(trace: dict[str, np.ndarray]) -> dict[str, float]:
    """Fraction of ECU ticks won by each loop."""
    al = trace["active_loop"].astype(int)
    return {name: float(np.mean(al == i)) for i, name in enumerate(LOOP_NAMES)}


def _first(t: np.ndarray, mask: np.ndarray) -> float:
    idx = np.flatnonzero(mask)
    return float(t[idx[0]]) if idx.size else math.nan


def pla_step_figures(tr: dict[str, np.ndarray], ecu: TurbojetEcuSettings) -> dict[str, float]:
    """Checkpoint figures of reference E2 (SLS PLA step at 2 s, chop at 14 s)."""
    t, n = tr["time_s"], tr["n_pct"] / 100.0
    up = (t >= 2.0) & (t < 14.0)
    down = t >= 14.0
    ndot = np.diff(n) / np.diff(t)
    cpr_98 = _first(t[up], tr["cpr"][up] >= 0.98 * ecu.cpr_max) - 2.0
    return {
        "n_max": float(n.max()),
        "cpr_max": float(tr["cpr"].max()),
        "tit_max_k": float(tr["tit_c"].max() + 273.15),
        "ndot_min": float(ndot.min()),
        "ndot_max": float(ndot.max()),
        "t_to_n95_s": _first(t[up], n[up] >= 0.95) - 2.0,
        "t_to_cpr98_s": cpr_98,
        "t_chop_to_n60_s": _first(t[down], n[down] < 0.6) - 14.0,
        "n_final": float(n[-1]),
        "fuel_min_kg_s": float(tr["fuel_cmd_kg_s"].min()),
    }


def manoeuvre_figures(tr: dict[str, np.ndarray]) -> dict[str, float]:
    """Checkpoint figures of reference E3 (flight manoeuvre)."""
    t = tr["time_s"]
    climb = (t >= 20.0) & (t <= 80.0)
    late = t >= 100.0
    share = loop_share(tr)
    nmax_s = float(np.sum(tr["active_loop"][(t >= 10) & (t <= 30)] == 1) * (t[1] - t[0]))
    return {
        "altitude_final_m": float(tr["altitude_m"][-1]),
        "n_start": float(tr["n_pct"][0] / 100),
        "cpr_start": float(tr["cpr"][0]),
        "thrust_start_kn": float(tr["thrust_kn"][0]),
        "climb_cpr_min": float(tr["cpr"][climb].min()),
        "climb_cpr_max": float(tr["cpr"][climb].max()),
        "climb_n_first": float(tr["n_pct"][_idx(t, 20.0)] / 100),
        "climb_n_last": float(tr["n_pct"][_idx(t, 80.0)] / 100),
        "climb_thrust_first_kn": float(tr["thrust_kn"][_idx(t, 12.0)]),
        "climb_thrust_last_kn": float(tr["thrust_kn"][_idx(t, 80.0)]),
        "tit_max_k": float(tr["tit_c"].max() + 273.15),
        "late_n": float(np.mean(tr["n_pct"][late]) / 100),
        "late_thrust_kn": float(np.mean(tr["thrust_kn"][late])),
        "nmax_loop_s": nmax_s,
        "pla_loop_share": share["pla"],
    }


def _idx(t: np.ndarray, when: float) -> int:
    return int(np.argmin(np.abs(t - when)))


def compare(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, float]:
    """MIL-vs-HIL differences (reference E4): max/rms of N, CPR, fuel, thrust; lag of N."""
    fd = 0.1268
    k = min(len(a["time_s"]), len(b["time_s"]))
    out: dict[str, float] = {}
    for key, scale, label in (
        ("n_pct", 1.0, "n_pct"),
        ("cpr", 1.0, "cpr"),
        ("fuel_kg_s", fd / 100.0, "fuel_pct"),
        ("thrust_kn", 3.528 / 100.0, "thrust_pct"),
    ):
        d = (a[key][:k] - b[key][:k]) / scale
        out[f"{label}_max"] = float(np.max(np.abs(d)))
        out[f"{label}_rms"] = float(np.sqrt(np.mean(d * d)))
    out["n_lag_s"] = xcorr_lag(a["time_s"][:k], a["n_pct"][:k], b["n_pct"][:k])
    return out


def xcorr_lag(t: np.ndarray, a: np.ndarray, b: np.ndarray, max_lag_s: float = 2.0) -> float:
    """Lag (s) of ``b`` behind ``a`` maximising the cross-correlation of their derivatives."""
    dt = float(t[1] - t[0])
    da, db = np.diff(a), np.diff(b)
    best, best_lag = -math.inf, 0
    for lag in range(int(max_lag_s / dt) + 1):
        c = float(np.dot(da[: len(da) - lag], db[lag:]))
        if c > best:
            best, best_lag = c, lag
    return best_lag * dt
