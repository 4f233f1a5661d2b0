"""The turbojet's named scenarios and their checkpoint figures (reference §4, E2-E4).

``flight-manoeuvre`` (E3): trim at 3 km and 210 m/s, power lever to maximum for a 10 deg
climb from 10 to 80 s, back to 50 deg; ``pla-step`` (E2): SLS power-lever step 0 -> 70 deg
and back. MIL runs ECU and engine in one process; HIL serves the engine in another process
(:mod:`plant.turbojet.hil`) and also reports the MIL-vs-HIL differences (E4).
"""

from __future__ import annotations

import math

from plant.checkpoints import Checkpoint, ScenarioResult, near, within
from plant.errors import UnknownNameError
from plant.turbojet.ecu import TurbojetEcuSettings
from plant.turbojet.experiments import (
    FLIGHT_MANOEUVRE,
    SLS_PLA_STEP,
    HilEmulation,
    compare,
    manoeuvre_figures,
    pla_step_figures,
    run_loop,
)

SCENARIOS = {"flight-manoeuvre": FLIGHT_MANOEUVRE, "pla-step": SLS_PLA_STEP}
REF = "turbojet_001 §4"


def manoeuvre_checks(f: dict[str, float]) -> list[Checkpoint]:
    """E3's expected figures (bands: the reference's where it gives one, else stated)."""
    r = f"{REF} E3"
    return [
        near("final altitude", f["altitude_final_m"], 5358.0, 20.0, "m", r),
        near("start n", f["n_start"], 0.915, 0.005, "-", r),
        near("start CPR", f["cpr_start"], 3.143, 0.01, "-", r),
        near("start thrust", f["thrust_start_kn"], 1.55, 0.03, "kN", r),
        within("climb CPR min", f["climb_cpr_min"], 3.98, 4.02, "-", r + " (4.00 +/- 0.02)"),
        within("climb CPR max", f["climb_cpr_max"], 3.98, 4.02, "-", r + " (4.00 +/- 0.02)"),
        within("climb n at 20 s", f["climb_n_first"], 0.99, 1.002, "-", r + " (1.00)"),
        near("climb n at 80 s", f["climb_n_last"], 0.97, 0.005, "-", r + " (0.97)"),
        near("climb thrust at 12 s", f["climb_thrust_first_kn"], 2.47, 0.074, "kN", r + " +/-3 %"),
        near("climb thrust at 80 s", f["climb_thrust_last_kn"], 1.83, 0.055, "kN", r + " +/-3 %"),
        within("TIT max", f["tit_max_k"], 0.0, 1205.0, "K", r),
        near("n after 100 s", f["late_n"], 0.90, 0.01, "-", r + " (~0.90)"),
        near("thrust after 100 s", f["late_thrust_kn"], 1.25, 0.05, "kN", r + " (~1.25)"),
        within("N_max loop at climb entry", f["nmax_loop_s"], 3.0, 8.0, "s", r + " (~5 s)"),
        within("PLA loop share", f["pla_loop_share"], 0.5, 1.0, "-", r + " (most ticks)"),
    ]


def pla_step_checks(f: dict[str, float], ecu: TurbojetEcuSettings) -> list[Checkpoint]:
    """E2's assertions."""
    r = f"{REF} E2"
    return [
        within("n max", f["n_max"], 0.0, 1.002, "-", r),
        within("CPR max", f["cpr_max"], 0.0, 4.01, "-", r),
        within("TIT max", f["tit_max_k"], 0.0, 1205.0, "K", r),
        within("ndot min", f["ndot_min"], ecu.ndot_dec - 0.01, math.inf, "1/s", r),
        within("ndot max", f["ndot_max"], -math.inf, max(ecu.acc_ndot) + 0.01, "1/s", r),
        near("time to n 0.95", f["t_to_n95_s"], 4.7, 0.5, "s", r),
        near("time to 98 % CPR", f["t_to_cpr98_s"], 5.7, 0.6, "s", r),
        near("chop to n < 0.6", f["t_chop_to_n60_s"], 3.5, 0.5, "s", r),
        near("final n (idle)", f["n_final"], 0.535, 0.003, "-", r),
        within("fuel min", f["fuel_min_kg_s"], ecu.fuel_min, math.inf, "kg/s", r),
    ]


def hil_checks(d: dict[str, float]) -> list[Checkpoint]:
    """E4's MIL-vs-HIL tolerances."""
    r = f"{REF} E4"
    return [
        within("MIL-HIL N rms", d["n_pct_rms"], 0.0, 0.5, "%", r),
        within("MIL-HIL N max", d["n_pct_max"], 0.0, 2.0, "%", r),
        within("MIL-HIL CPR rms", 100 * d["cpr_rms"] / 4.0, 0.0, 1.0, "%", r + " (of CPR 4)"),
        within("MIL-HIL fuel rms", d["fuel_pct_rms"], 0.0, 2.0, "%", r + " (of design fuel)"),
        within("MIL-HIL thrust rms", d["thrust_pct_rms"], 0.0, 2.0, "%", r + " (of 3.53 kN)"),
        within("MIL-HIL N lag", d["n_lag_s"], 0.0, 0.3, "s", r),
    ]


def run_scenario(
    name: str,
    *,
    hil: bool = False,
    emulate: bool = False,
    ecu_settings: TurbojetEcuSettings | None = None,
) -> ScenarioResult:
    """Run a named scenario MIL (or ``emulate``: MIL with the emulated rig I/O) or HIL."""
    if name not in SCENARIOS:
        raise UnknownNameError("turbojet scenario", name, tuple(SCENARIOS))
    prof = SCENARIOS[name]
    es = ecu_settings or TurbojetEcuSettings()
    mil = run_loop(prof, ecu_settings=es)
    stats: dict = {}
    trace, mode = mil, "mil"
    if hil:
        from plant.turbojet.hil import run_hil_loop

        trace, stats = run_hil_loop(prof, ecu_settings=es)
        mode = "hil"
    elif emulate:
        trace, mode = run_loop(prof, ecu_settings=es, hil=HilEmulation()), "mil-emulated-hil"
    if name == "flight-manoeuvre":
        figures = manoeuvre_figures(trace)
        checks = manoeuvre_checks(figures)
    else:
        figures = pla_step_figures(trace, es)
        checks = pla_step_checks(figures, es)
    if mode != "mil":
        diff = compare(mil, trace)
        figures.update({f"mil_vs_{mode}_{k}": v for k, v in diff.items()})
        checks += hil_checks(diff)
    return ScenarioResult(name, mode, trace, figures, checks, stats)
