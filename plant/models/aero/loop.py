"""The aviation diesel's fixed-step loop (numba): engine at 1 kHz, the ECU task at 100 Hz.

:func:`run` advances ``n_steps`` base steps. Before a base step that starts at or after the
next task time (scheduled by time, ``es[E_NEXT_T]``, not by step count), it runs the 100 Hz
task: the atmosphere (:func:`~plant.models.aero.kernel.update_ambient`) and the test ECU
(:func:`plant.ecu.aero.ecu_tick`) on the start-of-step speed; the rack it returns is held
until the next task. With an external ECU (``u[U_ECU_EXT] = 1``, a prototype ECU on the HIL
rig) the rack input ``u[U_RACK_EXT]`` drives the pump directly, every base step.
"""

from __future__ import annotations

import logging

import numpy as np
from numba import njit

from plant.ecu.aero import C_TS, E_NEXT_T, ecu_tick
from plant.models.aero.kernel import (
    RPM,
    U_ECU_EXT,
    U_ENGINE_ON,
    U_FUEL_CMD,
    U_RACK_EXT,
    U_SAFE,
    X_RACK,
    X_WE,
    engine_step,
    update_ambient,
)

log = logging.getLogger(__name__)


@njit(cache=True)
def run(
    n_steps: int,
    x: np.ndarray,
    u: np.ndarray,
    p: np.ndarray,
    flat: np.ndarray,
    index: np.ndarray,
    es: np.ndarray,
    c: np.ndarray,
    eflat: np.ndarray,
    eindex: np.ndarray,
    ctr: np.ndarray,
    h: float,
) -> None:
    """Advance ``n_steps`` base steps of ``h`` s; ``ctr[0]`` counts steps since the reset."""
    for _ in range(n_steps):
        t = ctr[0] * h
        if t >= es[E_NEXT_T] - 0.5 * h:
            es[E_NEXT_T] += c[C_TS]
            update_ambient(x, u, p)
            on = u[U_ENGINE_ON] > 0.5 and u[U_SAFE] < 0.5
            rack = ecu_tick(es, c, eflat, eindex, on, u[U_FUEL_CMD], x[X_WE] / RPM)
            if u[U_ECU_EXT] < 0.5:
                x[X_RACK] = rack
        if u[U_ECU_EXT] > 0.5:
            x[X_RACK] = min(max(u[U_RACK_EXT], 0.0), 100.0)
        engine_step(x, u, p, flat, index, h)
        ctr[0] += 1


# ------------------------------------------------------------------------------ numba caches
#: kernel module -> the modules whose numba functions it compiles in
KERNEL_DEPS: dict[str, tuple[str, ...]] = {
    "plant.models.aero.tables": (),
    "plant.models.aero.atmosphere": (),
    "plant.ecu.aero": ("plant.models.aero.tables",),
    "plant.models.aero.kernel": (
        "plant.models.aero.tables",
        "plant.models.aero.atmosphere",
        "plant.models.aero.params",
    ),
    "plant.models.aero.loop": (
        "plant.models.aero.kernel",
        "plant.models.aero.tables",
        "plant.models.aero.atmosphere",
        "plant.models.aero.params",
        "plant.ecu.aero",
    ),
}
_checked = False


def refresh_caches() -> int:
    """Drop the disk caches of kernel functions older than a module they compile in.

    numba invalidates a cached function only when its own file changes; :func:`run` inlines
    functions of five modules, so an edit to any of them must drop the stale caches. Runs once
    per process; returns the number of caches dropped.
    """
    global _checked
    if _checked:
        return 0
    _checked = True
    from plant.numba_cache import drop_stale_caches

    dropped = drop_stale_caches(KERNEL_DEPS)
    if dropped:
        log.info("dropped %d stale numba caches of the aviation diesel", dropped)
    return dropped
