"""Offline drive-cycle simulation (MIL): the plant's driver follows a cycle at 1 kHz.

:func:`simulate_cycle` runs a :class:`plant.executive.Plant` (engine + ECU + driveline +
vehicle + driver) over a shipped cycle and returns a :class:`CycleResult` with the recorded
trace and a summary.

Summary quantities
------------------
``distance_km``
    Integrated vehicle speed.
``fuel_l_100km``
    Integrated fuel mass flow / fuel density (``FUEL_DENSITY_KG_L`` = 0.832 kg/L, EN 590
    diesel at 15 degC) per distance.
``co2_g_km``
    Fuel mass x ``CO2_PER_FUEL`` = 3.16 kg CO2 per kg diesel (complete combustion of
    CH1.86: 44.01 / (12.011 + 1.86 x 1.008) = 3.16) per distance.
``nox_mg_km``, ``soot_mg_km``
    Integrated engine-out NOx and soot mass flows per distance.
``t_exh_max_c``
    Maximum exhaust (turbine inlet) temperature, sensor signal.
``tracking``
    Share of the record samples (0..1) inside the regulation tolerance band
    (+/- 2 km/h, +/- 1 s; :func:`plant.cycles.tracking_share`).
``wall_s``
    Wall-clock time of the simulation.

The integrals use the noise-free truth, sampled at every record (``record_hz``, trapezoidal
rule); the trace columns are the measured signals (with noise when ``noise=True``).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import pandas as pd

from plant.cycles import cycle_speed, load_cycle, tracking_share
from plant.errors import ConfigError

log = logging.getLogger(__name__)

#: Diesel density, kg/L (EN 590 reference at 15 degC).
FUEL_DENSITY_KG_L = 0.832
#: CO2 per fuel mass, kg/kg (diesel, complete combustion).
CO2_PER_FUEL = 3.16


@dataclass
class CycleResult:
    """Result of :func:`simulate_cycle`.

    Attributes
    ----------
    trace : pandas.DataFrame
        One row per record: ``time_s``, ``speed_demand_kmh``, every measured channel of the
        plant (``vehicle_kmh``, ``speed_rpm``, ``torque_nm``, ``gear``, ``clutch``, ...).
    summary : dict
        See the module docstring.
    cycle : str
        Cycle name.
    model : str
        Engine preset.
    """

    trace: pd.DataFrame
    summary: dict[str, float]
    cycle: str
    model: str
    info: dict[str, Any] = field(default_factory=dict)


def _integral(t: np.ndarray, v: np.ndarray) -> float:
    if t.size < 2:
        return 0.0
    return float(np.sum(0.5 * (v[1:] + v[:-1]) * np.diff(t)))


def simulate_cycle(
    cycle: str = "wltc3b",
    model: str = "pc-2.0",
    *,
    calibration: Any = None,
    seed: int = 0,
    method: Literal["euler", "rk4"] = "euler",
    noise: bool = False,
    record_hz: float = 10.0,
    progress: Callable[[float, float], None] | None = None,
    dt_s: float = 1e-3,
    preview_s: float = 0.3,
    start_temp_c: float | None = None,
) -> CycleResult:
    """Drive a shipped cycle with the plant's driver and record the trace.

    Parameters
    ----------
    cycle : str
        ``"wltc3b"`` or ``"nedc"``.
    model : str
        Engine preset.
    calibration : EcuCalibration, CalibrationData, str or Path, optional
        ECU calibration (default the shipped baseline); see :class:`plant.executive.Plant`.
    seed : int
        Noise seed.
    method : {"euler", "rk4"}
        Integration method.
    noise : bool
        Measurement noise on the trace columns (the summary always uses the truth).
    record_hz : float
        Trace sample rate; must divide the ECU rate (100 Hz), e.g. 1, 2, 5, 10, 20, 50, 100.
    progress : callable, optional
        Called as ``progress(sim_time_s, total_s)`` about every 10 s of simulated time.
    dt_s : float
        Base step (1 ms).
    preview_s : float
        How far ahead on the trace the driver looks (a test driver watches the trace on the
        driver's aid; 0 disables).
    start_temp_c : float, optional
        Coolant and oil temperature at the start (degC, -50..150). Default: the conditioned
        warm engine of the preset (90 degC). A cold start (e.g. 23 degC, as the WLTP test
        soaks the car) pays the cold friction until the engine warms, so the cold-start share
        of the cycle shows in the fuel figure.

    Returns
    -------
    CycleResult

    Raises
    ------
    UnknownNameError
        Unknown cycle or model (lists the valid names).
    ConfigError
        Bad ``record_hz`` / ``preview_s``.
    """
    from plant.executive import Plant

    wall0 = time.perf_counter()
    cyc = load_cycle(cycle)
    if not (isinstance(record_hz, int | float) and math.isfinite(record_hz) and record_hz > 0):
        raise ConfigError(
            f"record_hz must be a positive number, got {record_hz!r}", key="record_hz"
        )
    if not (math.isfinite(preview_s) and 0.0 <= preview_s <= 3.0):
        raise ConfigError("preview_s must be between 0 and 3 s", key="preview_s")
    plant = Plant(model, calibration=calibration, seed=seed, method=method, dt_s=dt_s, noise=noise)
    if start_temp_c is not None:
        _start_at(plant, start_temp_c)
    ecu_hz = 1.0 / plant.ecu_period_s
    ticks_per_rec = ecu_hz / record_hz
    if abs(ticks_per_rec - round(ticks_per_rec)) > 1e-9 or round(ticks_per_rec) < 1:
        raise ConfigError(
            f"record_hz={record_hz} must divide the ECU rate {ecu_hz:g} Hz", key="record_hz"
        )
    ticks_per_rec = round(ticks_per_rec)
    duration = float(cyc["time_s"].iloc[-1])
    n_ticks = round(duration / plant.ecu_period_s)
    n_rec = n_ticks // ticks_per_rec
    t_tick = np.arange(n_ticks) * plant.ecu_period_s
    vdem_all = cycle_speed(cyc, t_tick + preview_s)
    plant.set_inputs(vehicle_speed_demand_kmh=float(vdem_all[0]))

    rec = _drive(plant, vdem_all, n_rec, ticks_per_rec, round(10.0 * record_hz), progress)
    if not rec:
        raise ConfigError(f"cycle {cycle!r} is shorter than one record", key="cycle")
    truth, values = plant.recorded_channels(rec, noise=noise)
    t = rec["ctr"] * plant.dt_s
    trace = pd.DataFrame(values, columns=list(plant.channels))
    trace.insert(0, "time_s", t)
    trace.insert(1, "speed_demand_kmh", cycle_speed(cyc, t))
    tcol = {name: truth[:, k] for k, name in enumerate(plant.channels)}
    wall = time.perf_counter() - wall0
    summary = summarize(t, tcol, cyc)
    summary["wall_s"] = wall
    log.info(
        "%s on %s: %.2f L/100 km, tracking %.1f %%, %.1f s wall",
        cycle,
        model,
        summary["fuel_l_100km"],
        100 * summary["tracking"],
        wall,
    )
    return CycleResult(
        trace=trace,
        summary=summary,
        cycle=cycle,
        model=model,
        info={
            "method": method,
            "seed": seed,
            "record_hz": record_hz,
            "dt_s": dt_s,
            "noise": noise,
            "preview_s": preview_s,
            "vehicle": plant.vehicle.name,
            "start_temp_c": start_temp_c,
        },
    )


def _start_at(plant: Any, temp_c: float) -> None:
    """Reset ``plant`` to its own state with coolant and oil at ``temp_c`` (a cold start)."""
    from plant.models.engine import set_temperatures

    state = plant.snapshot()
    set_temperatures(state.arrays["x"], temp_c)
    plant.reset(state)


def _drive(
    plant: Any,
    vdem_all: np.ndarray,
    n_rec: int,
    ticks_per_rec: int,
    chunk_rec: int,
    progress: Callable[[float, float], None] | None,
) -> dict[str, np.ndarray]:
    """Run ``n_rec`` records of the speed demand ``vdem_all`` (per ECU tick) in chunks of
    ``chunk_rec`` records (about 10 s of simulated time per call); the joined records."""
    duration = len(vdem_all) * plant.ecu_period_s
    chunks: list[dict[str, np.ndarray]] = []
    done = 0
    chunk_rec = max(1, chunk_rec)
    while done < n_rec:
        k = min(chunk_rec, n_rec - done)
        a = done * ticks_per_rec
        chunks.append(plant.run_recorded(k, ticks_per_rec, vdem_all[a : a + k * ticks_per_rec]))
        done += k
        if progress is not None:
            progress(plant.time_s, duration)
    return {key: np.concatenate([c[key] for c in chunks]) for key in chunks[0]} if chunks else {}


def summarize(t: np.ndarray, ch: dict[str, np.ndarray], cyc: pd.DataFrame) -> dict[str, float]:
    """Cycle summary from noise-free channels (see the module docstring)."""
    dist_km = _integral(t, ch["vehicle_kmh"] / 3.6) / 1000.0
    fuel_kg = _integral(t, ch["fuel_kg_h"] / 3600.0)
    nox_g = _integral(t, ch["nox_g_h"] / 3600.0)
    soot_g = _integral(t, ch["soot_g_h"] / 3600.0)
    d = max(dist_km, 1e-9)
    return {
        "distance_km": dist_km,
        "duration_s": float(t[-1]) if t.size else 0.0,
        "fuel_kg": fuel_kg,
        "fuel_l_100km": fuel_kg / FUEL_DENSITY_KG_L / d * 100.0,
        "co2_g_km": fuel_kg * CO2_PER_FUEL * 1000.0 / d,
        "nox_mg_km": nox_g * 1000.0 / d,
        "soot_mg_km": soot_g * 1000.0 / d,
        "t_exh_max_c": float(np.max(ch["t_exh_c"])) if t.size else float("nan"),
        "tracking": tracking_share(cyc, t, ch["vehicle_kmh"]),
        "max_speed_error_kmh": float(np.max(np.abs(ch["vehicle_kmh"] - cycle_speed(cyc, t))))
        if t.size
        else 0.0,
        **(
            {"t_coolant_end_c": float(ch["t_coolant_c"][-1])}
            if t.size and "t_coolant_c" in ch
            else {}
        ),
    }
