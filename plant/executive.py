"""The fixed-step executive: engine + crankshaft + driveline at 1 kHz, ECU and driver at 100 Hz.

:class:`Plant` is the plant as the server, the bench and the offline simulation use it:
``reset(state)`` / ``set_inputs(...)`` / ``step(n)`` with no I/O (FMPy-style lifecycle; a
separate runner paces it and a separate server publishes it).

Inside, one numba function (:func:`plant.kernel.run`) advances everything: per base step
(default 1 ms) the engine kernel (:func:`plant.models.engine.engine_step`, explicit Euler or
RK4), the crankshaft, clutch, gearbox and vehicle (:func:`plant.models.driveline.driveline_step`);
every ``ecu_period_s / dt_s`` steps the driver (:func:`plant.models.driver.driver_tick`) and
the ECU (:func:`plant.ecu.ecu.ecu_tick`). Measurement noise is added outside the loop from a
counter-based generator keyed by ``(seed, step count, channel)``, so the noise depends only on
the seed and the simulated time, not on how often :meth:`Plant.measured` is called.

Parts and bench modes (the seed paper's HiL bench)
--------------------------------------------------
``part="both"`` (default) simulates engine, ECU, driveline, vehicle and driver together.
Dyno modes: ``"off"`` - the engine drives the vehicle through the clutch (as in the car);
``"vehicle"`` (M-alpha) - the dyno applies the load torque the vehicle model computes, which in
one process is the same coupling; ``"speed"`` (n-alpha test) - the dyno holds ``dyno_value``
rpm, the torque demand / pedal goes to the engine, the vehicle is decoupled; ``"torque"`` -
the dyno applies a fixed load torque ``dyno_value`` Nm.

``part="engine"`` is the engine + ECU on a dyno: ``"off"`` (free engine), ``"speed"``,
``"torque"`` and ``"vehicle"`` (the load torque ``dyno_value`` comes from a vehicle model
elsewhere, i.e. the same as ``"torque"``).

``part="vehicle"`` is clutch, gearbox, vehicle and driver only, for the split-process
coupling to an engine (real or simulated) over a link:

* M-alpha (``dyno_mode="vehicle"``): give the measured engine speed with
  ``set_inputs(engine_speed_rpm=...)``; the vehicle part returns in ``measured()["torque_nm"]``
  the clutch (load) torque that the engine's dyno must apply in torque mode.
* n-alpha (any other mode): give the measured engine torque with
  ``set_inputs(engine_torque_nm=...)``; the vehicle part integrates the crankshaft with the
  engine inertia and returns in ``measured()["speed_rpm"]`` the speed set-point that the
  engine's dyno must hold in speed mode.

In both cases ``measured()["pedal_pct"]`` is the driver's pedal the engine's ECU must get.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from plant import signals
from plant.ecu import ecu as ecu_mod
from plant.ecu.ecu import (
    I_OVR_ON,
    I_OVR_VAL,
    I_PEDAL,
    I_SAFE,
    I_SAFE_RAMP,
    I_SRC,
    I_START_REQ,
    I_TDEM,
    SRC_DRIVER,
    SRC_PEDAL,
    SRC_TORQUE,
)
from plant.ecu.labels import EcuCalibration
from plant.ecu.memory import EcuMemory
from plant.errors import ConfigError, PlantError, SignalError, UnknownNameError
from plant.kernel import (
    I_DYNO_T,
    I_EXT_N,
    I_EXT_T,
    I_IDLE,
    I_MODE,
    I_PART,
    I_SAFE_HOLD,
    I_SAFE_RATE,
    I_VDEM,
    N_IN,
    RPM,
    SRC_DS,
    SRC_PEDAL_CH,
    SRC_U,
    SRC_Y,
    add_noise_row,
    collect,
    gauss,
    refresh_kernel_caches,
    run,
    run_record,
)
from plant.models import driveline as dl
from plant.models import driver as drv
from plant.models import engine as eng
from plant.models import vehicle as veh
from plant.models.airpath import init_state
from plant.models.driveline import (
    K_COUPLED,
    K_DYNO_SPEED,
    K_DYNO_TORQUE,
    K_VEH_MALPHA,
    K_VEH_NALPHA,
    S_CLPOS,
    S_CLST,
    S_DYNO_RATE,
    S_DYNO_SET,
    S_DYNO_TARGET,
    S_GEAR,
    S_STARTER,
    S_V,
    S_WE,
)
from plant.models.driver import Q_PEDAL

log = logging.getLogger(__name__)


PART_CODES = {"both": 0, "engine": 1, "vehicle": 2}
DYNO_MODES = ("off", "speed", "torque", "vehicle")
METHODS = {"euler": 0, "rk4": 1}

#: Noise of the channels the executive itself produces: name -> (abs std, rel std).
OWN_NOISE: dict[str, tuple[float, float]] = {"speed_rpm": (0.5, 0.0), "vehicle_kmh": (0.03, 0.0)}


# ==================================================================================================
# State snapshot
# ==================================================================================================
@dataclass
class PlantState:
    """A full, copyable snapshot of a :class:`Plant` (for :meth:`Plant.reset`)."""

    model: str
    part: str
    arrays: dict[str, np.ndarray]
    info: dict[str, Any] = field(default_factory=dict)

    def copy(self) -> PlantState:
        """Deep copy."""
        return copy.deepcopy(self)


_ARRAYS = ("x", "u", "y", "ds", "es", "q", "inp", "ctr")


@dataclass
class _InputRequest:
    """A checked :meth:`Plant.set_inputs` call: values by name, dyno mode, overrides, clears."""

    values: dict[str, float]
    dyno_mode: str | None
    overrides: dict[str, float]
    clear: list[str]


def _finite(name: str, value: object) -> float:
    try:
        f = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise SignalError(f"input {name!r}: value {value!r} is not a number", signal=name) from None
    if not math.isfinite(f):
        raise SignalError(f"input {name!r}: value {f} is not finite", signal=name)
    return f


# ==================================================================================================
# The plant
# ==================================================================================================
class Plant:
    """Engine + ECU + driveline + vehicle + driver plant, stepped at a fixed rate.

    Parameters
    ----------
    model : str
        Engine preset (:data:`plant.models.engine.PRESET_NAMES`); the vehicle is the preset's
        default (:data:`plant.models.vehicle.MODEL_VEHICLE`).
    part : {"both", "engine", "vehicle"}
        What this process simulates (see the module docstring for the coupling).
    calibration : EcuCalibration, CalibrationData, str or Path, optional
        ECU calibration; default the shipped baseline. A
        :class:`~plant.ecu.caldata.CalibrationData` (or a calibration file, read with
        :func:`plant.ecu.formats.load_file`) may hold only some labels (e.g. the optimised
        maps); the others are taken from the baseline.
    seed : int
        Seed of the measurement noise.
    method : {"euler", "rk4"}
        Integration method of engine and driveline.
    dt_s : float
        Base step (engine, crankshaft, driveline), default 1 ms.
    ecu_period_s : float
        ECU and driver task period, an integer multiple of ``dt_s`` (default 10 ms).
    noise : bool
        Add measurement noise in :meth:`measured` (:meth:`truth` is always noise-free).

    Raises
    ------
    UnknownNameError
        Unknown model, part or method (lists the valid ones).
    ConfigError
        Bad step sizes or calibration.
    """

    def __init__(
        self,
        model: str = "pc-2.0",
        *,
        part: Literal["both", "engine", "vehicle"] = "both",
        calibration: Any = None,
        seed: int = 0,
        method: Literal["euler", "rk4"] = "euler",
        dt_s: float = 1e-3,
        ecu_period_s: float = 1e-2,
        noise: bool = True,
    ) -> None:
        if model not in eng.PRESET_NAMES:
            raise UnknownNameError("engine model preset", str(model), eng.PRESET_NAMES)
        if part not in PART_CODES:
            raise UnknownNameError("plant part", str(part), PART_CODES)
        if method not in METHODS:
            raise UnknownNameError("integration method", str(method), METHODS)
        dt_s = _finite("dt_s", dt_s)
        ecu_period_s = _finite("ecu_period_s", ecu_period_s)
        if not 1e-5 <= dt_s <= 5e-3:
            raise ConfigError(
                f"dt_s={dt_s}: must be between 1e-5 and 5e-3 s (the explicit "
                "engine integration is not stable above ~5 ms)",
                key="dt_s",
            )
        spt = round(ecu_period_s / dt_s)
        if spt < 1 or abs(spt * dt_s - ecu_period_s) > 1e-9 * max(1.0, ecu_period_s / dt_s):
            raise ConfigError(
                f"ecu_period_s={ecu_period_s} must be an integer multiple of dt_s={dt_s}",
                key="ecu_period_s",
            )
        if not isinstance(seed, int | np.integer) or isinstance(seed, bool) or seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {seed!r}", key="seed")
        refresh_kernel_caches()
        self.model = model
        self.part = part
        self.seed = int(seed)
        self.method = method
        self.dt_s = dt_s
        self.ecu_period_s = ecu_period_s
        self.noise = bool(noise)
        self._spt = int(spt)
        self._method = METHODS[method]
        self._p = eng.preset(model)
        pi = eng.PARAM_INDEX
        self.vehicle = veh.vehicle_for_model(model)
        self._vp = veh.pack(self.vehicle, float(self._p[pi["j_e"]]))
        self.calibration = self._resolve_calibration(calibration)
        self._flat, self._index, self._sc = ecu_mod.pack(self.calibration, self._p)
        #: The ECU's memory image (plant.ecu.memory): the calibration a tool writes by address
        #: is applied at the next ECU task (see _step_memory).
        self.ecu_memory = EcuMemory(self.calibration)
        self._cal_version = self.ecu_memory.version
        self._ovr_applied = self.ecu_memory.overrides()
        self._limits = ecu_mod.actuator_limits(self._p)
        self._idle = float(self.calibration.IdleSpd_Set)
        self._n_max = float(self._p[pi["n_max"]])
        self._t_max = float(np.max(self.calibration.PedalToTrq_KF.z))
        self._drp = drv.default_params(self._idle, self._n_max, self.vehicle.mass_kg)
        self._channels = self._channel_table()
        self._channel_arrays()
        self._meas_slots = self.ecu_memory.measurement_slots(self._ch_names)
        self._idle_state: PlantState | None = None
        self._dyno_mode = "off"
        self._dyno_value: float | None = None
        # work arrays (replaced by reset)
        self._x = np.zeros(eng.N_X)
        self._u = np.zeros(eng.N_U)
        self._y = np.zeros(eng.N_Y)
        self._ds = dl.new_state()
        self._es = ecu_mod.new_state(self._idle)
        self._q = drv.new_state()
        self._inp = np.zeros(N_IN)
        self._ctr = np.zeros(1, dtype=np.int64)
        self._empty = np.zeros(0)
        self.reset()

    # ------------------------------------------------------------------ configuration
    def _resolve_calibration(self, calibration: Any) -> EcuCalibration:
        base = ecu_mod.baseline_calibration(self.model)
        if calibration is None:
            return base
        if isinstance(calibration, EcuCalibration):
            if calibration.model != self.model:
                log.warning(
                    "calibration was made for %s, running it on %s", calibration.model, self.model
                )
            return calibration
        if isinstance(calibration, str | Path):
            from plant.ecu.formats import load_file

            calibration = load_file(calibration)
        from plant.ecu.caldata import CalibrationData
        from plant.ecu.labels import SPEC, from_caldata

        if not isinstance(calibration, CalibrationData):
            raise ConfigError(
                "calibration must be an EcuCalibration, a CalibrationData or a "
                f"file path, got {type(calibration).__name__}",
                key="calibration",
            )
        known = [n for n in calibration.names() if n in SPEC]
        if not known:
            raise ConfigError(
                "calibration has none of the ECU's labels (e.g. SOI_Main_KF, TrqToFuel_KF)",
                key="calibration",
            )
        missing = [n for n in SPEC if n not in calibration]
        if missing:
            log.info(
                "calibration lacks %d ECU labels, taken from the baseline: %s",
                len(missing),
                ", ".join(missing),
            )
        return from_caldata(calibration, base=base, model=self.model)

    def _channel_table(self) -> list[tuple[str, str, int]]:
        """(signal name, source array, index) for every channel of measured()."""
        out: list[tuple[str, str, int]] = []
        if self.part != "vehicle":
            out.append(("speed_rpm", "ds", S_WE))
            out.append(("torque_nm", "y", eng.Y_INDEX["torque_nm"]))
            for k, f in enumerate(ecu_mod.FACTOR_ORDER):
                out.append((f, "u", k))
            for name in eng.Y_NAMES:
                if name in signals.BY_NAME and name not in ("torque_nm", "fuel_mg"):
                    out.append((name, "y", eng.Y_INDEX[name]))
        else:
            out.append(("speed_rpm", "ds", S_WE))
            out.append(("torque_nm", "ds", dl.S_TLOAD))
        out.append(("pedal_pct", "pedal", 0))
        out.append(("vehicle_kmh", "ds", S_V))
        out.append(("gear", "ds", S_GEAR))
        out.append(("clutch", "ds", S_CLPOS))
        out.append(("brake_pct", "ds", dl.S_BRAKE))
        return out

    # ------------------------------------------------------------------ state
    def reset(self, state: PlantState | str | None = None) -> None:
        """Reset the plant.

        Parameters
        ----------
        state : PlantState, "idle", "off" or None
            None / ``"idle"``: engine running at idle (settled), vehicle at rest in neutral,
            dyno off, no overrides, time 0. ``"off"``: engine stopped at 0 rpm (start it
            with :meth:`start_engine`). A :class:`PlantState` from :meth:`snapshot` restores
            that state exactly.
        """
        if state is None or (isinstance(state, str) and state == "idle"):
            if self._idle_state is None:
                self._idle_state = self._make_idle()
            self._restore(self._idle_state)
            return
        if isinstance(state, str) and state == "off":
            self._set_off()
            return
        if not isinstance(state, PlantState):
            raise ConfigError(
                f"reset: state must be a snapshot() or 'idle'/'off', got {type(state).__name__}",
                key="state",
            )
        if state.model != self.model or state.part != self.part:
            raise ConfigError(
                f"reset: snapshot of a {state.model}/{state.part} plant cannot "
                f"restore a {self.model}/{self.part} plant",
                key="state",
            )
        self._restore(state)

    def _set_off(self) -> None:
        self._x = init_state(self._p, 0.0)
        self._u = np.array(
            [0.0, *(ecu_mod.lookup2(self._flat, self._index, k, 0.0, 0.0) for k in range(4))]
        )
        self._u[1:] = [
            min(max(v, self._limits[f][0]), self._limits[f][1])
            for v, f in zip(self._u[1:], ecu_mod.FACTOR_ORDER[1:], strict=True)
        ]
        self._y = np.zeros(eng.N_Y)
        eng.engine_outputs(self._x, self._u, 0.0, self._p, self._y)
        self._ds = dl.new_state()
        self._es = ecu_mod.new_state(0.0)
        self._q = drv.new_state()
        self._inp = self._default_inputs()
        self._ctr = np.zeros(1, dtype=np.int64)
        self._dyno_mode = "off"
        self._dyno_value = None
        self._apply_mode()

    def _default_inputs(self) -> np.ndarray:
        inp = np.zeros(N_IN)
        inp[I_SRC] = SRC_PEDAL  # pedal released: the idle controller has full authority
        inp[I_SAFE_RAMP] = 0.5
        inp[I_IDLE] = self._idle
        inp[I_SAFE_RATE] = self.vehicle.safe_ramp_rpm_s
        inp[I_PART] = PART_CODES[self.part]
        inp[I_EXT_N] = self._idle
        return inp

    def _make_idle(self) -> PlantState:
        """Settle the engine at idle (noise-free) and keep that as the default state."""
        t0 = time.perf_counter()
        self._set_off()
        self._ds[S_WE] = self._idle * RPM
        self._es = ecu_mod.new_state(self._idle)
        if self.part != "vehicle":
            t_fric = 0.0
            fuel0 = ecu_mod.lookup2(self._flat, self._index, ecu_mod.L_FUEL, self._idle, t_fric)
            egr0 = ecu_mod.lookup2(self._flat, self._index, ecu_mod.L_EGR, self._idle, 0.0)
            vgt0 = ecu_mod.lookup2(self._flat, self._index, ecu_mod.L_VGT, self._idle, 0.0)
            self._x = init_state(self._p, self._idle, fuel_mg=fuel0, egr_pct=egr0, vgt_pct=vgt0)
            self._u[0] = fuel0
            eng.engine_outputs(self._x, self._u, self._idle, self._p, self._y)
            # integrator preset to the torque the engine needs to idle
            self._es[ecu_mod.E_I] = min(
                max(-float(self._y[eng.Y_TORQUE_NM]), 0.0), float(self.calibration.IdleTrq_Max)
            )
            self._step_raw(round(6.0 / self.dt_s))
            if not math.isfinite(self._ds[S_WE]) or abs(self.speed_rpm - self._idle) > 50.0:
                raise PlantError(
                    f"{self.model}: engine does not settle at idle "
                    f"({self.speed_rpm:.0f} rpm after 6 s, set-point "
                    f"{self._idle:.0f} rpm)"
                )
        self._ctr[0] = 0
        self._ds[dl.S_X] = 0.0
        state = self.snapshot()
        log.debug(
            "%s/%s idle state settled in %.2f s wall",
            self.model,
            self.part,
            time.perf_counter() - t0,
        )
        return state

    def snapshot(self) -> PlantState:
        """Full state (arrays copied, plus the bench settings), for :meth:`reset`."""
        arrays = {n: getattr(self, f"_{n}").copy() for n in _ARRAYS}
        info = {"dyno_mode": self._dyno_mode, "dyno_value": self._dyno_value}
        return PlantState(self.model, self.part, arrays, info)

    def _restore(self, state: PlantState) -> None:
        for n in _ARRAYS:
            setattr(self, f"_{n}", state.arrays[n].copy())
        self._dyno_mode = state.info.get("dyno_mode", "off")
        self._dyno_value = state.info.get("dyno_value")

    # ------------------------------------------------------------------ inputs
    def set_inputs(
        self,
        *,
        dyno_mode: str | None = None,
        dyno_value: float | None = None,
        torque_demand_nm: float | None = None,
        pedal_pct: float | None = None,
        overrides: Mapping[str, float] | None = None,
        clear_overrides: Iterable[str] | bool = False,
        vehicle_speed_demand_kmh: float | None = None,
        engine_speed_rpm: float | None = None,
        engine_torque_nm: float | None = None,
    ) -> dict[str, list[str]]:
        """Set bench inputs; arguments left at None keep their value.

        Parameters
        ----------
        dyno_mode : {"off", "speed", "torque", "vehicle"}, optional
            Bench control mode (see the module docstring).
        dyno_value : float, optional
            Speed set-point (rpm) in speed mode, load torque (Nm) in torque mode. Entering
            speed mode without a value holds the current speed.
        torque_demand_nm : float, optional
            Engine torque demand to the ECU (makes the torque demand the active source).
        pedal_pct : float, optional
            Accelerator pedal (makes the pedal the active source).
        overrides : mapping, optional
            Calibration factor -> value (:data:`plant.signals.FACTORS`), merged into the
            active overrides; the ECU uses them instead of its maps.
        clear_overrides : bool or iterable of str
            True clears every override, an iterable clears those factors (before
            ``overrides`` is merged).
        vehicle_speed_demand_kmh : float, optional
            Driver's target speed (makes the driver model the active source).
        engine_speed_rpm, engine_torque_nm : float, optional
            ``part="vehicle"`` only: the engine's measured speed (M-alpha) / torque (n-alpha).

        Returns
        -------
        dict
            ``{"clamped": [...]}``: the signals whose value was clamped to its limits; and
            ``"ignored"``: the inputs that were not applied (in the safe state, or that the
            simulated part has no use for, e.g. a speed demand to ``part="engine"``).

        Raises
        ------
        SignalError
            A NaN / infinite value (naming the input), or an unknown override factor
            (listing the valid ones).
        UnknownNameError
            Unknown dyno mode.
        """
        req = self._validate_inputs(
            dyno_mode,
            {
                "dyno_value": dyno_value,
                "torque_demand_nm": torque_demand_nm,
                "pedal_pct": pedal_pct,
                "vehicle_speed_demand_kmh": vehicle_speed_demand_kmh,
                "engine_speed_rpm": engine_speed_rpm,
                "engine_torque_nm": engine_torque_nm,
            },
            overrides,
            clear_overrides,
        )
        ignored = self._filter_inputs(req)
        clamped = self._apply_inputs(req)
        out: dict[str, list[str]] = {"clamped": sorted(set(clamped))}
        if ignored:
            out["ignored"] = ignored
        return out

    def _validate_inputs(
        self,
        dyno_mode: str | None,
        values: Mapping[str, float | None],
        overrides: Mapping[str, float] | None,
        clear_overrides: Iterable[str] | bool,
    ) -> _InputRequest:
        """Check every argument of :meth:`set_inputs` (nothing is applied if anything is bad)."""
        vals = {name: _finite(name, v) for name, v in values.items() if v is not None}
        if dyno_mode is not None and dyno_mode not in DYNO_MODES:
            raise UnknownNameError("dyno mode", str(dyno_mode), DYNO_MODES)
        ovr: dict[str, float] = {}
        if overrides:
            if not isinstance(overrides, Mapping):
                raise SignalError("overrides must be a mapping factor -> value", signal="overrides")
            signals.check_values(overrides, allowed=signals.FACTORS)
            ovr = {k: float(v) for k, v in overrides.items()}
        to_clear: list[str] = []
        if clear_overrides is True:
            to_clear = list(ecu_mod.FACTOR_ORDER)
        elif clear_overrides not in (False, None):
            if isinstance(clear_overrides, str):
                clear_overrides = [clear_overrides]
            to_clear = list(clear_overrides)  # type: ignore[arg-type]
            for name in to_clear:
                if name not in signals.FACTORS:
                    raise SignalError(
                        f"unknown override {name!r}; valid: {', '.join(signals.FACTORS)}",
                        signal=name,
                        valid=signals.FACTORS,
                    )
        return _InputRequest(vals, dyno_mode, ovr, to_clear)

    def _filter_inputs(self, req: _InputRequest) -> list[str]:
        """Drop (and name) the inputs not applied: those the simulated part has no use for, and
        demands, dyno commands and overrides while the safe state is latched."""
        ignored: list[str] = []
        vals = req.values
        not_here = (
            (("vehicle_speed_demand_kmh",) if self.part == "engine" else ())
            + (("engine_speed_rpm", "engine_torque_nm") if self.part != "vehicle" else ())
            + (("torque_demand_nm",) if self.part == "vehicle" else ())
        )
        for name in not_here:
            if name in vals:
                ignored.append(name)
                del vals[name]
        if self.part == "vehicle" and req.overrides:
            ignored.append("overrides")
            req.overrides = {}
        if self.safe:
            for name in ("dyno_value", "torque_demand_nm", "pedal_pct", "vehicle_speed_demand_kmh"):
                if name in vals:
                    ignored.append(name)
                    del vals[name]
            if req.dyno_mode is not None:
                ignored.append("dyno_mode")
                req.dyno_mode = None
            if req.overrides:
                ignored.append("overrides")
                req.overrides = {}
        return ignored

    def _apply_inputs(self, req: _InputRequest) -> list[str]:
        """Write a validated, filtered request into the input vector; return what was clamped."""
        clamped: list[str] = []

        def clamp(sig: str, v: float, lo: float, hi: float) -> float:
            if v < lo or v > hi:
                clamped.append(sig)
                log.debug("%s=%g clamped to [%g, %g]", sig, v, lo, hi)
                return min(max(v, lo), hi)
            return v

        inp, vals, dyno_mode = self._inp, req.values, req.dyno_mode
        for name in req.clear:
            inp[I_OVR_ON + ecu_mod.FACTOR_ORDER.index(name)] = 0.0
        for name, v in req.overrides.items():
            lo, hi = self._limits[name]
            k = ecu_mod.FACTOR_ORDER.index(name)
            inp[I_OVR_VAL + k] = clamp(name, v, lo, hi)
            inp[I_OVR_ON + k] = 1.0
        if "torque_demand_nm" in vals:
            inp[I_TDEM] = clamp("torque_nm", vals["torque_demand_nm"], 0.0, self._t_max)
            inp[I_SRC] = SRC_TORQUE
        if "pedal_pct" in vals:
            inp[I_PEDAL] = clamp("pedal_pct", vals["pedal_pct"], 0.0, 100.0)
            inp[I_SRC] = SRC_PEDAL
        if "vehicle_speed_demand_kmh" in vals:
            inp[I_VDEM] = clamp("vehicle_kmh", vals["vehicle_speed_demand_kmh"], 0.0, 250.0)
            inp[I_SRC] = SRC_DRIVER
        if "engine_speed_rpm" in vals:
            inp[I_EXT_N] = clamp(
                "speed_rpm", vals["engine_speed_rpm"], 0.0, signals.BY_NAME["speed_rpm"].high
            )
        if "engine_torque_nm" in vals:
            sig = signals.BY_NAME["torque_nm"]
            inp[I_EXT_T] = clamp("torque_nm", vals["engine_torque_nm"], sig.low, sig.high)
        if "dyno_value" in vals:
            mode = dyno_mode or self._dyno_mode
            v = vals["dyno_value"]
            if mode == "speed":
                v = clamp("speed_rpm", v, 0.0, self._n_max)
            else:
                v = clamp("torque_nm", v, -1.5 * self._t_max, 1.5 * self._t_max)
            self._dyno_value = v
        if dyno_mode is not None:
            if dyno_mode != self._dyno_mode and "dyno_value" not in vals:
                self._dyno_value = None
            self._dyno_mode = dyno_mode
        if dyno_mode is not None or "dyno_value" in vals:
            self._apply_mode()
        return clamped

    def _apply_mode(self) -> None:
        mode, val = self._dyno_mode, self._dyno_value
        inp, ds = self._inp, self._ds
        if self.part == "vehicle":
            inp[I_MODE] = K_VEH_MALPHA if mode == "vehicle" else K_VEH_NALPHA
            return
        if mode == "speed":
            if inp[I_MODE] != K_DYNO_SPEED:
                ds[S_DYNO_SET] = ds[S_WE] / RPM
            ds[S_DYNO_TARGET] = ds[S_DYNO_SET] if val is None else val
            ds[S_DYNO_RATE] = self.vehicle.dyno_ramp_rpm_s
            inp[I_MODE] = K_DYNO_SPEED
        elif mode == "torque" or (mode == "vehicle" and self.part == "engine"):
            inp[I_MODE] = K_DYNO_TORQUE
            inp[I_DYNO_T] = 0.0 if val is None else val
        elif self.part == "engine":  # off: free engine
            inp[I_MODE] = K_DYNO_TORQUE
            inp[I_DYNO_T] = 0.0
        else:
            inp[I_MODE] = K_COUPLED

    # ------------------------------------------------------------------ stepping
    def _arrays(self) -> tuple[np.ndarray, ...]:
        """The state arrays the kernel takes, in the order of :data:`plant.kernel.ARRAYS`."""
        return (
            self._x,
            self._u,
            self._y,
            self._p,
            self._ds,
            self._vp,
            self._es,
            self._flat,
            self._index,
            self._sc,
            self._q,
            self._drp,
            self._inp,
        )

    def _step_raw(self, n: int, vdem: np.ndarray | None = None) -> None:
        vd = self._empty if vdem is None else vdem
        run(int(n), self._spt, self._method, self.dt_s, self._arrays(), vd, self._ctr)
        if not (
            math.isfinite(self._ds[S_WE])
            and math.isfinite(self._y[eng.Y_TORQUE_NM])
            and math.isfinite(self._ds[S_V])
        ):
            raise PlantError(f"plant diverged at t={self.time_s:.3f} s (non-finite state)")

    def step(self, n: int = 1) -> dict[str, float]:
        """Advance ``n`` base steps and return :meth:`measured`.

        Raises
        ------
        ConfigError
            ``n`` is not a non-negative integer.
        PlantError
            The simulation diverged.
        """
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
            raise ConfigError(f"step: n must be a non-negative integer, got {n!r}", key="n")
        if n:
            self._run_steps(int(n))
        return self.measured()

    def advance(self, n: int) -> None:
        """Advance ``n`` base steps without reading the outputs (see :meth:`step`)."""
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
            raise ConfigError(f"advance: n must be a non-negative integer, got {n!r}", key="n")
        if n:
            self._run_steps(int(n))

    def _run_steps(self, n: int) -> None:
        mem = self.ecu_memory
        if mem.version != self._cal_version or mem.sampler is not None:
            self._step_memory(n)
        else:
            self._step_raw(n)

    def _step_memory(self, n: int) -> None:
        """Step ``n`` base steps, applying a new calibration of the ECU memory at the next
        ECU task and calling the memory's sampler (XCP DAQ) on its period."""
        mem = self.ecu_memory
        sampler = mem.sampler
        every = max(1, round(sampler.period_s / self.dt_s)) if sampler is not None else 0
        while n > 0:
            k = n
            if mem.version != self._cal_version:
                to_task = (-int(self._ctr[0])) % self._spt
                if to_task == 0:
                    self._apply_memory()
                else:
                    k = min(k, to_task)
            if every:
                k = min(k, every - int(self._ctr[0]) % every)
            self._step_raw(k)
            n -= k
            if every and int(self._ctr[0]) % every == 0:
                self.measured()  # refresh the measurement RAM
                sampler.sample(int(self._ctr[0]), self.time_s)

    def _apply_memory(self) -> None:
        """Run the ECU on the calibration last published in its memory image."""
        mem = self.ecu_memory
        self._cal_version = mem.version
        cal = mem.calibration
        self.calibration = cal
        self._flat, self._index, self._sc = ecu_mod.pack(cal, self._p)
        self._idle = float(cal.IdleSpd_Set)
        self._t_max = float(np.max(cal.PedalToTrq_KF.z))
        self._inp[I_IDLE] = self._idle
        self._idle_state = None  # reset() settles idle again with the new calibration
        self._apply_memory_overrides()
        log.info("ECU calibration from the memory image applied at t=%.3f s", self.time_s)

    def _apply_memory_overrides(self) -> None:
        """Factor overrides written into the memory image's online labels (changed ones)."""
        ena, val = self.ecu_memory.overrides()
        old_ena, old_val = self._ovr_applied
        self._ovr_applied = (ena, val)
        if self.safe or self.part == "vehicle":
            return
        for k, f in enumerate(ecu_mod.FACTOR_ORDER):
            if ena[k] == old_ena[k] and val[k] == old_val[k]:
                continue
            lo, hi = self._limits[f]
            self._inp[I_OVR_VAL + k] = min(max(float(val[k]), lo), hi)
            self._inp[I_OVR_ON + k] = float(ena[k] > 0.5)

    def run_recorded(
        self, n_rec: int, ticks_per_rec: int, vdem_kmh: np.ndarray | None = None
    ) -> dict[str, np.ndarray]:
        """Run ``n_rec`` records of ``ticks_per_rec`` ECU tasks each and return the state after
        every record (for :meth:`recorded_channels`; the offline simulation's fast path).

        Parameters
        ----------
        n_rec, ticks_per_rec : int
            Number of records and ECU tasks per record (positive).
        vdem_kmh : numpy.ndarray, optional
            One vehicle speed demand per ECU task of the call (the driver follows it; the last
            value is held); None keeps the current demand.

        Returns
        -------
        dict
            ``"y"``, ``"u"``, ``"ds"``, ``"q"``, ``"es"`` (records x state size) and ``"ctr"``
            (the step counter of each record).

        Raises
        ------
        ConfigError
            Bad counts. PlantError: the simulation diverged.
        """
        for name, v in (("n_rec", n_rec), ("ticks_per_rec", ticks_per_rec)):
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ConfigError(f"run_recorded: {name} must be a positive integer", key=name)
        n_rec, ticks = int(n_rec), int(ticks_per_rec)
        rec = {n: np.empty((n_rec, getattr(self, f"_{n}").size)) for n in ("y", "u", "ds", "q")}
        rec["es"] = np.empty((n_rec, self._es.size))
        rec["ctr"] = np.empty(n_rec, dtype=np.int64)
        vdem = self._empty if vdem_kmh is None else np.ascontiguousarray(vdem_kmh, dtype=float)
        run_record(
            n_rec,
            ticks * self._spt,
            self._spt,
            self._method,
            self.dt_s,
            self._arrays(),
            vdem,
            self._ctr,
            rec["y"],
            rec["u"],
            rec["ds"],
            rec["q"],
            rec["es"],
            rec["ctr"],
        )
        if not np.all(np.isfinite(rec["ds"][:, S_WE])):
            raise PlantError(f"simulation diverged near t={self.time_s:.1f} s")
        return rec

    def recorded_channels(
        self, rec: Mapping[str, np.ndarray], *, noise: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Channels of :attr:`channels` (records x channels) from :meth:`run_recorded` output.

        Returns ``(truth, values)``: unit-converted noise-free values, and the same with the
        seeded measurement noise when ``noise`` (else the truth again).
        """
        n = rec["q"].shape[0]
        src = int(self._inp[I_SRC])
        if src == SRC_DRIVER:
            pedal = rec["q"][:, Q_PEDAL]
        elif src == SRC_PEDAL:
            pedal = np.full(n, self._inp[I_PEDAL])
        else:
            pedal = np.zeros(n)
        raw = np.column_stack(
            [pedal if s == "pedal" else rec[s][:, i] for _, s, i in self._channels]
        )
        truth = self._convert(raw)
        return truth, (self._add_noise(truth, rec["ctr"]) if noise else truth)

    @property
    def ecu_ticks(self) -> int:
        """ECU tasks since the reset."""
        return int(self._ctr[0]) // self._spt

    def start_engine(self) -> None:
        """Engage the starter (the ECU cranks until ``Start_SpdOff`` or gives up after 5 s)."""
        if self.part == "vehicle":
            raise PlantError("part='vehicle' has no engine to start")
        self._inp[I_START_REQ] = 1.0
        self._es[ecu_mod.E_START_T] = 0.0

    # ------------------------------------------------------------------ outputs
    def _channel_arrays(self) -> None:
        codes = {"ds": SRC_DS, "y": SRC_Y, "u": SRC_U, "pedal": SRC_PEDAL_CH}
        n = len(self._channels)
        self._ch_src = np.array([codes[s] for _, s, _ in self._channels], dtype=np.int64)
        self._ch_idx = np.array([i for _, _, i in self._channels], dtype=np.int64)
        scale = np.ones(n)
        for k, (_, s, i) in enumerate(self._channels):
            if s == "ds" and i == S_WE:
                scale[k] = 1.0 / RPM
            elif s == "ds" and i == S_V:
                scale[k] = 3.6
            elif s == "ds" and i == dl.S_BRAKE:
                scale[k] = 100.0
        self._ch_scale = scale
        self._ch_round = np.array([name == "gear" for name, _, _ in self._channels])
        a = np.zeros(n)
        r = np.zeros(n)
        lo = np.full(n, -np.inf)
        hi = np.full(n, np.inf)
        for k, (name, _, _) in enumerate(self._channels):
            std = eng.NOISE_STD.get(name) or OWN_NOISE.get(name)
            if std:
                a[k], r[k] = std
                lo[k], hi[k] = signals.BY_NAME[name].low, signals.BY_NAME[name].high
        self._nstd = (a, r, lo, hi)
        self._ch_names = [c[0] for c in self._channels]
        self._ch_buf = np.empty(n)
        self._noisy_buf = np.empty(n)

    def _truth_vector(self) -> np.ndarray:
        out = self._ch_buf
        collect(
            self._ds,
            self._y,
            self._u,
            self._pedal(),
            self._ch_src,
            self._ch_idx,
            self._ch_scale,
            self._ch_round,
            out,
        )
        return out

    def _pedal(self) -> float:
        src = int(self._inp[I_SRC])
        if src == SRC_DRIVER:
            return float(self._q[Q_PEDAL])
        if src == SRC_PEDAL:
            return float(self._inp[I_PEDAL])
        return 0.0

    def _convert(self, raw: np.ndarray) -> np.ndarray:
        """Unit conversion of raw channel matrices (rad/s -> rpm, m/s -> km/h, 0..1 -> %)."""
        out = raw * self._ch_scale[None, :]
        out[:, self._ch_round] = np.round(out[:, self._ch_round])
        return out

    def _add_noise(self, values: np.ndarray, counters: np.ndarray) -> np.ndarray:
        a, r, lo, hi = self._nstd
        z = np.empty(values.shape)
        gauss(self.seed, np.asarray(counters, dtype=np.int64), values.shape[1], z)
        noisy = values + z * (a + r * np.abs(values))
        # keep the signals' physical ranges (no negative concentrations)
        return np.clip(noisy, lo, hi)

    def truth(self) -> dict[str, float]:
        """Noise-free values of every channel of :meth:`measured`, plus ``time_s``."""
        out = dict(zip(self._ch_names, self._truth_vector().tolist(), strict=True))
        out["time_s"] = self.time_s
        return out

    def measured(self) -> dict[str, float]:
        """Every measured signal (plant.signals names) with seeded noise, plus ``time_s``.

        Engine channels, the actuator set-points the ECU applies (``fuel_mg``, ``soi_deg``,
        ``rail_bar``, ``egr_pct``, ``vgt_pct``), ``pedal_pct`` and the vehicle side
        (``vehicle_kmh``, ``gear``, ``clutch`` 0..1, ``brake_pct``). For ``part="vehicle"``
        only the vehicle side, ``speed_rpm`` and ``torque_nm`` (the coupling set-points).
        """
        vec = self._truth_vector()
        if self.noise:
            a, r, lo, hi = self._nstd
            add_noise_row(self.seed, int(self._ctr[0]), vec, a, r, lo, hi, self._noisy_buf)
            vec = self._noisy_buf
        self.ecu_memory.store_measurements(self._meas_slots, vec)
        out = dict(zip(self._ch_names, vec.tolist(), strict=True))
        out["time_s"] = self.time_s
        return out

    @property
    def channels(self) -> tuple[str, ...]:
        """Names of the channels of :meth:`measured` (without ``time_s``)."""
        return tuple(c[0] for c in self._channels)

    @property
    def time_s(self) -> float:
        """Simulated time since the reset, s."""
        return float(self._ctr[0]) * self.dt_s

    @property
    def speed_rpm(self) -> float:
        """True engine speed, rpm."""
        return float(self._ds[S_WE]) / RPM

    @property
    def clutch_state(self) -> str:
        """``"open"``, ``"slipping"`` or ``"locked"``."""
        return ("open", "slipping", "locked")[int(self._ds[S_CLST] + 0.5)]

    @property
    def ecu_status(self) -> dict[str, float | str]:
        """ECU internals: torque demand, idle PID, active limiter, fuel limits."""
        es = self._es
        lim = ("none", "full_load", "smoke", "governor")[int(es[ecu_mod.E_LIMIT] + 0.5)]
        return {
            "torque_demand_nm": float(es[ecu_mod.E_TDEM]),
            "driver_demand_nm": float(es[ecu_mod.E_TDRV]),
            "idle_torque_nm": float(es[ecu_mod.E_TIDLE]),
            "idle_active": bool(es[ecu_mod.E_ACTIVE] > 0.5),
            "idle_integrator_nm": float(es[ecu_mod.E_I]),
            "limiter": lim,
            "fuel_max_full_load_mg": float(es[ecu_mod.E_FMAX_FL]),
            "fuel_max_smoke_mg": float(es[ecu_mod.E_FMAX_SMOKE]),
            "starter": bool(self._ds[S_STARTER] > 0.5),
            "overrides": {
                f: float(self._inp[I_OVR_VAL + k])
                for k, f in enumerate(ecu_mod.FACTOR_ORDER)
                if self._inp[I_OVR_ON + k] > 0.5
            },
        }

    @property
    def dyno_mode(self) -> str:
        """Current bench control mode."""
        return self._dyno_mode

    @property
    def max_torque_nm(self) -> float:
        """Largest torque demand the ECU accepts (top of ``PedalToTrq_KF``), Nm."""
        return self._t_max

    @property
    def max_speed_rpm(self) -> float:
        """The engine's speed limit (the preset's ``n_max``), rpm."""
        return self._n_max

    @property
    def limits(self) -> dict[str, tuple[float, float]]:
        """Actuator limits: factor -> (low, high)."""
        return dict(self._limits)

    # ------------------------------------------------------------------ safe state
    def enter_safe_state(self, fuel_ramp_s: float = 0.5) -> None:
        """Latch the safe state: fuel ramped to zero, overrides dropped, the dyno holds the
        speed during the ramp and then ramps to idle; the driver declutches and brakes.

        Demand, dyno and override inputs are ignored until :meth:`clear_safe_state`.
        """
        ramp = _finite("fuel_ramp_s", fuel_ramp_s)
        if ramp < 0:
            raise ConfigError("fuel_ramp_s must not be negative", key="fuel_ramp_s")
        inp = self._inp
        if inp[I_SAFE] > 0.5:
            return
        log.warning("plant enters the safe state at t=%.3f s", self.time_s)
        inp[I_SAFE] = 1.0
        inp[I_SAFE_RAMP] = max(ramp, self.ecu_period_s)
        inp[I_OVR_ON : I_OVR_ON + 5] = 0.0
        if self.part != "vehicle":
            self._dyno_mode = "speed"
            self._dyno_value = None
            ds = self._ds
            ds[S_DYNO_SET] = ds[S_WE] / RPM
            ds[S_DYNO_TARGET] = ds[S_DYNO_SET]
            ds[S_DYNO_RATE] = self.vehicle.dyno_ramp_rpm_s
            inp[I_MODE] = K_DYNO_SPEED
            inp[I_SAFE_HOLD] = max(ramp, self.ecu_period_s)

    def clear_safe_state(self) -> None:
        """Unlatch the safe state: fuel enabled again, the demands zeroed (torque, pedal,
        vehicle speed) and the dyno back to ``"off"`` - the state after :meth:`reset`, so the
        idle controller takes the engine over."""
        if self._inp[I_SAFE] > 0.5:
            log.info("plant safe state cleared at t=%.3f s", self.time_s)
        if self._inp[I_SAFE] > 0.5:
            # resume from zero demand (the old set-points are not re-applied), dyno off
            self._inp[I_TDEM] = 0.0
            self._inp[I_PEDAL] = 0.0
            self._inp[I_VDEM] = 0.0
            self._inp[I_SRC] = SRC_PEDAL  # released pedal: the idle controller has authority
            self._inp[I_SAFE] = 0.0
            self._inp[I_SAFE_HOLD] = 0.0
            self._dyno_mode = "off"
            self._dyno_value = None
            self._apply_mode()

    @property
    def safe(self) -> bool:
        """True while the safe state is latched."""
        return bool(self._inp[I_SAFE] > 0.5)
