"""The car diesel's numba kernel: the fixed-step loop of engine, crankshaft, driveline, driver
and ECU, the channel gather, the counter-based measurement noise, and the numba cache check.

:func:`run` advances everything in place: per base step (default 1 ms) the engine kernel
(:func:`plant.models.engine.engine_step`, explicit Euler or RK4), the crankshaft, clutch,
gearbox and vehicle (:func:`plant.models.driveline.driveline_step`); every ``spt`` steps the
driver (:func:`plant.models.driver.driver_tick`) and the ECU (:func:`plant.ecu.ecu.ecu_tick`).
:func:`run_record` runs it in records and stores the state after each (the offline
simulation). The input vector is the ECU's inputs followed by the executive part
(:data:`I_MODE` ... :data:`I_PART`). No Python objects: :class:`plant.executive.Plant` owns the
arrays and calls these functions.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from numba import njit

from plant.ecu.ecu import (
    I_PEDAL,
    I_SAFE,
    I_SRC,
    N_I_ECU,
    SRC_DRIVER,
    ecu_tick,
)
from plant.models import driveline as dl
from plant.models import engine as eng
from plant.models.driveline import (
    K_COUPLED,
    K_DYNO_SPEED,
    K_VEH_MALPHA,
    K_VEH_NALPHA,
    S_CLPOS,
    S_CLST,
    S_DYNO_RATE,
    S_DYNO_TARGET,
    S_GEAR,
    S_STARTER,
    S_V,
    S_WE,
    driveline_step,
)
from plant.models.driver import Q_BRAKE, Q_CLUTCH, Q_GEAR, Q_PEDAL, driver_tick
from plant.numba_cache import drop_stale_caches

log = logging.getLogger(__name__)

RPM = math.pi / 30.0

# --- executive part of the input vector (after the ECU inputs) ------------------------------
I_MODE = N_I_ECU  # kernel mode K_*
I_DYNO_T = N_I_ECU + 1  # dyno load torque, Nm (torque modes)
I_VDEM = N_I_ECU + 2  # vehicle speed demand, km/h
I_EXT_N = N_I_ECU + 3  # part vehicle: engine speed from outside, rpm
I_EXT_T = N_I_ECU + 4  # part vehicle: engine torque from outside, Nm
I_SAFE_HOLD = N_I_ECU + 5  # s left holding the speed in the safe state
I_IDLE = N_I_ECU + 6  # idle speed (safe-state ramp target), rpm
I_SAFE_RATE = N_I_ECU + 7  # rpm/s
I_PART = N_I_ECU + 8  # 0 both, 1 engine, 2 vehicle
N_IN = N_I_ECU + 9

#: The plant's state arrays in the order of the ``arrays`` tuple :func:`run` takes: engine
#: state, inputs, outputs and parameters; driveline state and vehicle parameters; ECU state;
#: the packed calibration (flat values, index, scalars); driver state and parameters; the
#: input vector (ECU inputs, then the executive part).
ARRAYS = ("x", "u", "y", "p", "ds", "vp", "es", "flat", "index", "sc", "q", "drp", "inp")


# ==================================================================================================
# The numba loop
# ==================================================================================================
@njit(cache=True)
def run(
    n_steps: int,
    spt: int,
    method: int,
    dt: float,
    arrays: tuple[np.ndarray, ...],
    vdem: np.ndarray,
    ctr: np.ndarray,
) -> None:
    """Advance the plant by ``n_steps`` base steps (all arrays updated in place).

    ``arrays`` holds the state arrays named in :data:`ARRAYS`, in that order. ``ctr[0]``
    counts base steps since the reset; the ECU / driver task runs before the base step
    whenever ``ctr[0] % spt == 0``. ``vdem[k]`` is the vehicle speed demand of the k-th task
    of this call (the last value is held), so a caller can feed a cycle at 100 Hz.
    """
    x, u, y, p, ds, vp, es, flat, index, sc, q, drp, inp = arrays
    part = int(inp[I_PART] + 0.5)
    dte = dt * spt
    tick = 0
    nv = vdem.shape[0]
    for _ in range(n_steps):
        if ctr[0] % spt == 0:
            mode = int(inp[I_MODE] + 0.5)
            vd = vdem[min(tick, nv - 1)] if nv > 0 else inp[I_VDEM]
            inp[I_VDEM] = vd
            tick += 1
            safe = inp[I_SAFE]
            # safe state: hold the speed, then ramp to idle
            if safe > 0.5 and inp[I_SAFE_HOLD] > 0.0:
                inp[I_SAFE_HOLD] -= dte
                if inp[I_SAFE_HOLD] <= 0.0:
                    ds[S_DYNO_TARGET] = inp[I_IDLE]
                    ds[S_DYNO_RATE] = inp[I_SAFE_RATE]
            n_e = ds[S_WE] / RPM
            if (
                part != 1
                and int(inp[I_SRC] + 0.5) == SRC_DRIVER
                and mode in (K_COUPLED, K_VEH_MALPHA, K_VEH_NALPHA, K_DYNO_SPEED)
            ):
                driver_tick(
                    q, drp, vp, flat, index, ds[S_V], vd, n_e, int(ds[S_CLST] + 0.5), dte, safe
                )
                ds[S_GEAR] = q[Q_GEAR]
                ds[S_CLPOS] = q[Q_CLUTCH]
                ds[dl.S_BRAKE] = q[Q_BRAKE]
            if part != 2:
                pedal = q[Q_PEDAL] if int(inp[I_SRC] + 0.5) == SRC_DRIVER else inp[I_PEDAL]
                ds[S_STARTER] = ecu_tick(es, inp, pedal, n_e, y, flat, index, sc, dte, u)
        mode = int(inp[I_MODE] + 0.5)
        if part == 2:
            t_e = inp[I_EXT_T]
        elif ds[S_WE] <= 0.0 and ds[S_STARTER] < 0.5:
            # engine at standstill: no gas exchange, the air path keeps its state (the
            # mean-value model is not meant for 0 rpm); outputs refreshed
            eng.engine_outputs(x, u, 0.0, p, y)
            t_e = y[eng.Y_TORQUE_NM]
        else:
            eng.engine_step(x, u, ds[S_WE] / RPM, p, dt, method, y)
            t_e = y[eng.Y_TORQUE_NM]
        driveline_step(ds, vp, t_e, dt, method, mode, inp[I_DYNO_T], inp[I_EXT_N] * RPM)
        ctr[0] += 1


@njit(cache=True)
def run_record(
    n_rec: int,
    steps_per_rec: int,
    spt: int,
    method: int,
    dt: float,
    arrays: tuple[np.ndarray, ...],
    vdem: np.ndarray,
    ctr: np.ndarray,
    rec_y: np.ndarray,
    rec_u: np.ndarray,
    rec_d: np.ndarray,
    rec_q: np.ndarray,
    rec_e: np.ndarray,
    rec_ctr: np.ndarray,
) -> None:
    """Run ``n_rec`` records of ``steps_per_rec`` steps (:func:`run`), storing the state
    after each.

    ``vdem`` holds one demand per ECU task for the whole call.
    """
    _x, u, y, _p, ds, _vp, es, _flat, _index, _sc, q, _drp, _inp = arrays
    ticks_per_rec = steps_per_rec // spt
    for k in range(n_rec):
        a = k * ticks_per_rec
        b = min(a + ticks_per_rec, vdem.shape[0])
        run(steps_per_rec, spt, method, dt, arrays, vdem[a:b], ctr)
        rec_y[k, :] = y
        rec_u[k, :] = u
        rec_d[k, :] = ds
        rec_q[k, :] = q
        rec_e[k, :] = es
        rec_ctr[k] = ctr[0]


SRC_DS, SRC_Y, SRC_U, SRC_PEDAL_CH = 0, 1, 2, 3


@njit(cache=True)
def collect(
    ds: np.ndarray,
    y: np.ndarray,
    u: np.ndarray,
    pedal: float,
    src: np.ndarray,
    idx: np.ndarray,
    scale: np.ndarray,
    rnd: np.ndarray,
    out: np.ndarray,
) -> None:
    """Gather the measured channels (unit-converted) from the state arrays into ``out``."""
    for k in range(src.shape[0]):
        s = src[k]
        if s == SRC_DS:
            v = ds[idx[k]]
        elif s == SRC_Y:
            v = y[idx[k]]
        elif s == SRC_U:
            v = u[idx[k]]
        else:
            v = pedal
        v *= scale[k]
        if rnd[k]:
            v = np.floor(v + 0.5)
        out[k] = v


@njit(cache=True)
def _splitmix(z: np.uint64) -> np.uint64:
    z = z + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@njit(cache=True)
def gauss(seed: int, counter: np.ndarray, n_ch: int, out: np.ndarray) -> None:
    """Standard normal numbers ``out[k, c]`` keyed by ``(seed, counter[k], channel c)``."""
    s = _splitmix(np.uint64(seed) + np.uint64(0x632BE59BD9B4E019))
    for k in range(counter.shape[0]):
        base = _splitmix(s ^ _splitmix(np.uint64(counter[k])))
        for c in range(n_ch):
            h1 = _splitmix(base + np.uint64(2 * c + 1))
            h2 = _splitmix(h1 ^ np.uint64(0xD1B54A32D192ED03))
            u1 = ((h1 >> np.uint64(11)) + np.uint64(1)) * (1.0 / 9007199254740993.0)
            u2 = (h2 >> np.uint64(11)) * (1.0 / 9007199254740992.0)
            out[k, c] = math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


@njit(cache=True)
def add_noise_row(
    seed: int,
    counter: int,
    vec: np.ndarray,
    a: np.ndarray,
    r: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    out: np.ndarray,
) -> None:
    """``out = clip(vec + N(0, 1) * (a + r |vec|), lo, hi)`` with the keyed generator."""
    z = np.empty((1, vec.shape[0]))
    c = np.empty(1, dtype=np.int64)
    c[0] = counter
    gauss(seed, c, vec.shape[0], z)
    for k in range(vec.shape[0]):
        v = vec[k] + z[0, k] * (a[k] + r[k] * abs(vec[k]))
        out[k] = min(max(v, lo[k]), hi[k])


# ==================================================================================================
# numba cache coherence
# ==================================================================================================
#: module of numba kernel functions -> the kernel modules its functions inline
_KERNEL_DEPS: dict[str, tuple[str, ...]] = {
    "plant.models.presets": (),
    "plant.models.combustion": ("plant.models.presets",),
    "plant.models.engine": ("plant.models.combustion", "plant.models.presets"),
    "plant.models.airpath": (
        "plant.models.engine",
        "plant.models.combustion",
        "plant.models.presets",
    ),
    "plant.models.vehicle": (),
    "plant.models.driveline": ("plant.models.vehicle",),
    "plant.ecu.ecu": (),
    "plant.models.driver": ("plant.ecu.ecu", "plant.models.driveline", "plant.models.vehicle"),
    "plant.kernel": (
        "plant.models.engine",
        "plant.models.combustion",
        "plant.models.presets",
        "plant.models.vehicle",
        "plant.models.driveline",
        "plant.ecu.ecu",
        "plant.models.driver",
    ),
}
_caches_checked = False


def refresh_kernel_caches() -> int:
    """Drop numba disk caches that are older than any kernel source file.

    numba invalidates a cached function only when *its own* file changes, but the executive's
    loop inlines functions from several modules (engine, driveline, driver, ECU). This drops
    every cached kernel function whose cache index is older than the newest of those source
    files (:func:`plant.numba_cache.drop_stale_caches`), so an edited dependency is never run
    from a stale cache. Called once per process by :class:`Plant`; returns the number of
    caches dropped.
    """
    global _caches_checked
    if _caches_checked:
        return 0
    _caches_checked = True
    dropped = drop_stale_caches(_KERNEL_DEPS)
    if dropped:
        log.info("dropped %d stale numba kernel caches", dropped)
    return dropped
