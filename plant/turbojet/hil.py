"""Turbojet HIL: the ECU here, the engine + FCU in ``python -m plant serve`` (plant.rig).

The served plant is the family's ``turbojet`` with ``ecu_internal=0`` (the FCU servo follows
``ext_fuel_cmd_kg_s``), trimmed at the profile's start. Every ECU period this process reads
the newest measurement, runs the min-max ECU and sends the fuel command with the flight
condition of the profile.
"""

from __future__ import annotations

import numpy as np

from plant.rig import run_hil
from plant.turbine_common import hil_stats
from plant.turbojet.ecu import TurbojetEcu, TurbojetEcuSettings
from plant.turbojet.experiments import TRACE, FlightProfile


def run_hil_loop(
    profile: FlightProfile,
    *,
    ecu_settings: TurbojetEcuSettings | None = None,
) -> tuple[dict[str, np.ndarray], dict]:
    """Closed loop over the rig link; (trace per ECU tick, statistics)."""
    es = ecu_settings or TurbojetEcuSettings()
    ecu = TurbojetEcu(es)
    prof = profile.sample()

    def at(key: str, t: float) -> float:
        return float(np.interp(t, prof["t"], prof[key]))

    pla0 = at("pla", 0.0)
    params = {"ecu_internal": 0, "pla0_deg": pla0, "altitude0_m": at("alt", 0.0)}
    params["mach0"] = at("mach", 0.0)
    state = {"first": True}

    def controller(t: float, y: dict[str, float]) -> dict[str, float]:
        if state["first"]:
            ecu.reset(y["fuel_cmd_kg_s"], y["n_rpm"], y["cpr"], pla0)
            state["first"] = False
        cmd = ecu.tick(y["n_rpm"], y["cpr"], at("pla", t))
        tn = t + es.period_s
        return {
            "ext_fuel_cmd_kg_s": cmd,
            "altitude_m": at("alt", tn),
            "mach": at("mach", tn),
            "pla_deg": at("pla", t),
            "cpr_dem_ecu": ecu.cpr_dem,
            "active_loop_ecu": float(ecu.active_loop),
        }

    res = run_hil(
        "turbojet",
        controller,
        period_s=es.period_s,
        duration_s=profile.t_end_s,
        params=params,
    )
    cols = {
        "time_s": "time_s",
        "pla_deg": "pla_deg",
        "altitude_m": "altitude_m",
        "n_pct": "n_pct",
        "n_rpm": "n_rpm",
        "cpr": "cpr",
        "cpr_dem": "cpr_dem_ecu",
        "tit_c": "tit_c",
        "thrust_kn": "thrust_kn",
        "fuel_cmd_kg_s": "ext_fuel_cmd_kg_s",
        "fuel_kg_s": "fuel_kg_s",
        "servo_pct": "servo_pct",
        "pump_rpm": "pump_rpm",
        "active_loop": "active_loop_ecu",
        "ndot_pct_s": "ndot_pct_s",
        "surge_flag": "surge_flag",
    }
    trace = {k: np.array([r[v] for r in res.rows]) for k, v in cols.items()}
    trace["meas_time_s"] = np.array([r["meas_time_s"] for r in res.rows])
    for k in TRACE:
        if k not in trace:
            trace[k] = np.array([at(_PROFILE_KEYS.get(k, "pla"), t) for t in trace["time_s"]])
    return trace, hil_stats(res, trace)


_PROFILE_KEYS = {"mach": "mach", "tas_m_s": "tas", "gamma_deg": "gamma"}
