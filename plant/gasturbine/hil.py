"""Gas-turbine HIL: the controller here, the engine in ``python -m plant serve`` (plant.rig).

The served plant is the family's ``gt-2shaft`` with ``ecu_internal=0`` (fuel valve and VIGV
follow ``ext_fuel_cmd_kg_s`` / ``ext_vigv_cmd_deg``), trimmed at the profile's first load.
Every sampling period this process reads the newest N_GG and N_PT, runs the min-max
controller and sends fuel, VIGV and the load demand of the profile.
"""

from __future__ import annotations

import numpy as np

from plant.gasturbine.controller import GtController, GtControllerSettings
from plant.gasturbine.experiments import LoadProfile
from plant.rig import run_hil
from plant.turbine_common import hil_stats


def run_hil_loop(
    profile: LoadProfile,
    *,
    settings: GtControllerSettings | None = None,
) -> tuple[dict[str, np.ndarray], dict]:
    """Closed loop over the rig link; (trace per controller tick, statistics)."""
    cs = settings or GtControllerSettings()
    ctl = GtController(cs)
    state = {"first": True}

    def controller(t: float, y: dict[str, float]) -> dict[str, float]:
        if state["first"]:
            ctl.reset(y["fuel_kg_s"], y["n_gg_rpm"], y["n_pt_rpm"])
            state["first"] = False
        fuel, vigv = ctl.tick(y["n_gg_rpm"], y["n_pt_rpm"], tit_c=y["tit_c"])
        return {
            "ext_fuel_cmd_kg_s": fuel,
            "ext_vigv_cmd_deg": vigv,
            "load_mw": profile.load_mw(t + cs.period_s),
            "active_loop_ecu": float(ctl.active_loop),
            "load_dem_mw": profile.load_mw(t),
        }

    res = run_hil(
        "gt-2shaft",
        controller,
        period_s=cs.period_s,
        duration_s=profile.t_end_s,
        params={"ecu_internal": 0, "load0_mw": profile.load_mw(0.0)},
    )
    rows = res.rows
    trace = {
        "time_s": np.array([r["time_s"] for r in rows]),
        "meas_time_s": np.array([r["meas_time_s"] for r in rows]),
        "load_dem_mw": np.array([r["load_dem_mw"] for r in rows]),
        "n_gg_pct": np.array([100 * r["n_gg_rpm"] / cs.n_gg_d_rpm for r in rows]),
        "n_pt_pct": np.array([100 * r["n_pt_rpm"] / cs.n_pt_d_rpm for r in rows]),
        "fuel_cmd_kg_s": np.array([r["ext_fuel_cmd_kg_s"] for r in rows]),
        "active_loop": np.array([r["active_loop_ecu"] for r in rows]),
    }
    for k in ("fuel_kg_s", "vigv_deg", "tit_c", "egt_c", "power_mw", "ndot_gg_pct_s"):
        trace[k] = np.array([r[k] for r in rows])
    return trace, hil_stats(res, trace)
