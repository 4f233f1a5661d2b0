"""The aviation diesel (``aero-diesel``) as a member of the plant family.

:class:`AeroDieselPlant` implements :class:`plant.family.PlantModel` around the numba loop of
:mod:`plant.models.aero.loop`: a turbocharged 6-cylinder boxer diesel driving a constant-speed
propeller directly, with its test ECU (``shared/reference/aero_diesel_000.md``). Engine model
at 1 kHz, ECU task at 100 Hz.

Inputs (``set``)
    ``engine_on`` (master switch; a rising edge at rest engages the starter), ``fuel_cmd_pct``
    (pilot's lever), ``prop_speed_set_rpm`` (governor), ``altitude_m``, ``t_base_c``,
    ``airspeed_mps`` (ambient), ``rack_ext_pct`` with ``ecu_external`` = 1 (the rack from a
    prototype ECU on the HIL rig instead of the built-in one), ``fuel_cutoff`` (shut-off
    valve), ``load_torque_nm`` (accessory load: alternator, pumps) and the idle
    controller's calibration ``idle_speed_rpm``, ``idle_kp``, ``idle_ki``, ``idle_kd`` (as a
    calibration tool writes them into a running ECU).
Outputs (``get``)
    :data:`plant.models.aero.kernel.Y_NAMES` plus ``ecu_mode`` (off / crank / idle_pid /
    pilot) and ``pid_out_pct``.
Parameters (``reset``)
    ``starter_mode`` (A: speed ramp with overrunning clutch, B: torque-speed line),
    ``rigid_shaft`` (0/1), ``t_start_c`` (every temperature at the reset) and
    ``engine_running`` (0: at rest, the default; 1: started and settled at idle, the clock
    set back to 0).

Safe state (the server's watchdog): fuel off (shut-off valve and rack 0), starter off, the
governor drives the pitch to the fine stop; demands are ignored until
:meth:`~AeroDieselPlant.clear_safe_state`, which resumes with ``engine_on`` = 0 and the lever
at 0 (a restart needs a new ``engine_on`` edge).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant.ecu import aero as ecu
from plant.errors import ConfigError, PlantError
from plant.family import PlantModel, PlantSignal, SetReport
from plant.models.aero import kernel as K
from plant.models.aero.loop import refresh_caches, run
from plant.models.aero.params import AeroParams, pack

NAME = "aero-diesel"
DESCRIPTION = "aviation diesel, 6-cyl boxer 172 kW, constant-speed propeller, test ECU"

_S = PlantSignal


def _inputs(cal: ecu.AeroEcuParams | None = None) -> tuple[PlantSignal, ...]:
    cal = cal or ecu.AeroEcuParams()
    return (
        _S("engine_on", "-", 0, 1, "input", "Master switch (edge at rest cranks)", 0.0, (), 1.0),
        _S("fuel_cmd_pct", "%", 0, 100, "input", "Pilot's fuel lever (rack demand)", 0.0),
        _S("prop_speed_set_rpm", "rpm", 1800, 2400, "input", "Governor set speed", 2200.0),
        _S("altitude_m", "m", -500, 20000, "input", "Pressure altitude", 0.0, (), 1.0),
        _S("t_base_c", "degC", -40, 50, "input", "Sea-level temperature of the day", 15.0),
        _S("airspeed_mps", "m/s", 0, 90, "input", "True airspeed", 0.0),
        _S("rack_ext_pct", "%", 0, 100, "input", "Rack from an external ECU", 0.0),
        _S("ecu_external", "-", 0, 1, "input", "1: rack_ext_pct drives the pump", 0.0, (), 1.0),
        _S("fuel_cutoff", "-", 0, 1, "input", "Fuel shut-off valve closed (1)", 0.0, (), 1.0),
        _S("load_torque_nm", "Nm", 0, 200, "input", "Accessory load on the crankshaft", 0.0),
        _S("idle_speed_rpm", "rpm", 500, 1200, "input", "ECU: idle set-point", cal.idle_rpm),
        _S("idle_kp", "%/rpm", 0, 2, "input", "ECU: idle PID gain Kp", cal.kp, (), 1e-4),
        _S("idle_ki", "%/(rpm s)", 0, 5, "input", "ECU: idle PID gain Ki", cal.ki, (), 1e-4),
        _S("idle_kd", "% s/rpm", 0, 0.2, "input", "ECU: idle PID gain Kd", cal.kd, (), 1e-5),
    )


#: (name, unit, min, max, description, resolution) of the kernel outputs, in Y_NAMES order.
_OUTPUTS: tuple[tuple[str, str, float, float, str, float], ...] = (
    ("speed_rpm", "rpm", 0, 3000, "Engine (crankshaft) speed", 0.25),
    ("prop_speed_rpm", "rpm", 0, 3000, "Propeller speed", 0.25),
    ("crank_deg", "deg", 0, 720, "Crank angle in the 4-stroke cycle", 0.1),
    ("torque_nm", "Nm", -500, 1000, "Engine brake torque (cylinders - friction)", 0.1),
    ("shaft_torque_nm", "Nm", -1000, 2000, "Propeller shaft torque", 0.1),
    ("power_kw", "kW", -50, 200, "Engine brake power", 0.01),
    ("fuel_mg", "mg", 0, 100, "Injected fuel per stroke and cylinder (mean)", 0.01),
    ("fuel_kg_h", "kg/h", 0, 45, "Fuel mass flow", 0.01),
    ("rack_pct", "%", 0, 100, "Pump rack position", 0.01),
    ("t_fuel_c", "degC", -60, 80, "Fuel temperature", 0.1),
    ("p_amb_bar", "bar", 0.05, 1.1, "Ambient static pressure", 1e-4),
    ("t_amb_c", "degC", -120, 60, "Ambient static temperature", 0.1),
    ("rho_kg_m3", "kg/m3", 0.05, 1.6, "Air density", 1e-4),
    ("k_amb", "-", 0, 1, "Ambient torque correction", 1e-4),
    ("p_boost_bar", "bar", 0.05, 3.5, "Boost pressure (absolute)", 1e-3),
    ("t_int_c", "degC", -120, 120, "Intake air temperature", 0.1),
    ("p_exh_bar", "bar", 0.05, 4.0, "Exhaust pressure (absolute)", 1e-3),
    ("t_exh_c", "degC", -120, 900, "Exhaust temperature", 0.1),
    ("turbo_krpm", "krpm", 0, 130, "Turbocharger speed", 0.01),
    ("cht1_c", "degC", -120, 300, "Cylinder head temperature, cylinder 1", 0.1),
    ("cht2_c", "degC", -120, 300, "Cylinder head temperature, cylinder 2", 0.1),
    ("cht3_c", "degC", -120, 300, "Cylinder head temperature, cylinder 3", 0.1),
    ("cht4_c", "degC", -120, 300, "Cylinder head temperature, cylinder 4", 0.1),
    ("cht5_c", "degC", -120, 300, "Cylinder head temperature, cylinder 5", 0.1),
    ("cht6_c", "degC", -120, 300, "Cylinder head temperature, cylinder 6", 0.1),
    ("oil_p_bar", "bar", 0, 6.5, "Oil pressure", 1e-3),
    ("oil_t_c", "degC", -60, 150, "Oil temperature", 0.1),
    ("prop_pitch_deg", "deg", 12, 40, "Propeller blade pitch", 0.01),
    ("thrust_n", "N", -500, 5000, "Propeller thrust", 0.1),
    ("prop_torque_nm", "Nm", -500, 1500, "Propeller aerodynamic torque", 0.1),
    ("starter_on", "-", 0, 1, "Starter engaged", 1.0),
    ("starter_torque_nm", "Nm", 0, 1000, "Starter torque on the crankshaft", 0.1),
)


def _outputs() -> tuple[PlantSignal, ...]:
    out = [_S(n, u, lo, hi, "output", d, resolution=r) for n, u, lo, hi, d, r in _OUTPUTS]
    out.append(
        _S(
            "ecu_mode",
            "-",
            0,
            3,
            "output",
            "ECU mode",
            None,
            ("off", "crank", "idle_pid", "pilot"),
            1,
        )
    )
    out.append(_S("pid_out_pct", "%", 0, 100, "output", "Idle PID output before the selector"))
    return tuple(out)


def _parameters() -> tuple[PlantSignal, ...]:
    return (
        _S("starter_mode", "-", 0, 1, "parameter", "Starter model", 0.0, ("A", "B"), 1.0),
        _S("rigid_shaft", "-", 0, 1, "parameter", "One rigid mass (1)", 0.0, (), 1.0),
        _S("t_start_c", "degC", -40, 50, "parameter", "Every temperature at the reset", 15.0),
        _S("engine_running", "-", 0, 1, "parameter", "1: reset to settled idle", 0.0, (), 1.0),
    )


_U_OF = {
    "engine_on": K.U_ENGINE_ON,
    "fuel_cmd_pct": K.U_FUEL_CMD,
    "prop_speed_set_rpm": K.U_PROP_SET,
    "altitude_m": K.U_ALT,
    "t_base_c": K.U_TBASE_C,
    "airspeed_mps": K.U_AIRSPEED,
    "rack_ext_pct": K.U_RACK_EXT,
    "ecu_external": K.U_ECU_EXT,
    "fuel_cutoff": K.U_FUEL_CUTOFF,
    "load_torque_nm": K.U_LOAD,
}
_C_OF = {
    "idle_speed_rpm": ecu.C_IDLE,
    "idle_kp": ecu.C_KP,
    "idle_ki": ecu.C_KI,
    "idle_kd": ecu.C_KD,
}
#: inputs ignored while the safe state is latched
_DEMANDS = ("engine_on", "fuel_cmd_pct", "rack_ext_pct", "ecu_external", "fuel_cutoff")


@dataclass
class AeroState:
    """A copy of every array of :class:`AeroDieselPlant` (for :meth:`~AeroDieselPlant.restore`)."""

    arrays: dict[str, np.ndarray]
    inputs: dict[str, float]
    params: dict[str, float] = dataclasses.field(default_factory=dict)

    def copy(self) -> AeroState:
        """Deep copy."""
        return AeroState(
            {k: v.copy() for k, v in self.arrays.items()}, dict(self.inputs), dict(self.params)
        )


_ARRAYS = ("x", "u", "es", "c", "ctr", "p")  # p: the starter mode / rigid shaft reset


class AeroDieselPlant(PlantModel):
    """The aviation diesel with its propeller and test ECU (see the module docstring).

    Parameters
    ----------
    params : AeroParams, optional
        Physical parameters and tables (default: the reference's).
    ecu_params : AeroEcuParams, optional
        ECU calibration (default: the reference's gains).
    dt_s : float
        Base step, default 1 ms (the semi-implicit shaft integration needs ``dt_s <= 3 ms``).
    calibration : CalibrationData, str or Path, optional
        ECU labels (``AeroIdle_Kp`` ..., :data:`plant.ecu.aero.LABELS`) overriding
        ``ecu_params``, e.g. the DCM a transient DoE exported; other labels are refused.
    """

    name = NAME
    description = DESCRIPTION

    def __init__(
        self,
        params: AeroParams | None = None,
        ecu_params: ecu.AeroEcuParams | None = None,
        *,
        dt_s: float = 1e-3,
        calibration: Any = None,
    ) -> None:
        self.params = params if params is not None else AeroParams()
        self.ecu_params = ecu_params if ecu_params is not None else ecu.AeroEcuParams()
        if calibration is not None:
            self.ecu_params = self.ecu_params.with_labels(_label_values(calibration))
        if not isinstance(self.params, AeroParams):
            raise ConfigError(
                f"{NAME}: params must be an AeroParams, got {type(self.params).__name__}",
                key="params",
            )
        if not isinstance(self.ecu_params, ecu.AeroEcuParams):
            raise ConfigError(
                f"{NAME}: ecu_params must be an AeroEcuParams, got "
                f"{type(self.ecu_params).__name__}",
                key="ecu_params",
            )
        try:
            dt = float(dt_s)
        except (TypeError, ValueError):
            raise ConfigError(f"dt_s {dt_s!r} is not a number", key="dt_s") from None
        if not (math.isfinite(dt) and 1e-5 <= dt <= 3e-3):
            raise ConfigError(f"dt_s={dt_s}: must be between 1e-5 and 3e-3 s", key="dt_s")
        spt = self.ecu_params.period_s / dt
        if abs(spt - round(spt)) > 1e-9 * spt or round(spt) < 1:
            raise ConfigError(
                f"the ECU period {self.ecu_params.period_s} s must be a multiple of dt_s={dt}",
                key="dt_s",
            )
        refresh_caches()
        self.dt_s = dt
        self._signals = (*_inputs(self.ecu_params), *_outputs(), *_parameters())
        self._par = {s.name: float(s.start) for s in _parameters()}
        self._y = np.zeros(K.N_Y)
        self._idle_state: AeroState | None = None
        self.reset()

    # -- model description --------------------------------------------------------------
    def signals(self) -> tuple[PlantSignal, ...]:
        return self._signals

    @property
    def model_rate_hz(self) -> float:
        return 1.0 / self.dt_s

    @property
    def control_rate_hz(self) -> float:
        return 1.0 / self.ecu_params.period_s

    # -- lifecycle ------------------------------------------------------------------------
    def reset(self, **params: float) -> None:
        vals, _ = self.validate_inputs(params, "parameter")
        changed = any(self._par[k] != v for k, v in vals.items() if k != "engine_running")
        self._par.update(vals)
        if changed:
            self._idle_state = None
        mode = "AB"[int(self._par["starter_mode"])]
        phys = dataclasses.replace(
            self.params, starter_mode=mode, rigid=self._par["rigid_shaft"] >= 0.5
        )
        self._p, self._flat, self._index = pack(phys)
        self._c, self._eflat, self._eindex = ecu.pack(self.ecu_params)
        if self._par["engine_running"] >= 0.5:
            if self._idle_state is None:
                self._idle_state = self._settle_idle()
            self._load(self._idle_state)
            return
        self._set_rest()

    def _set_rest(self) -> None:
        self._u = np.zeros(K.N_U)
        ins = self.inputs()
        for s in ins:
            if s.name in _U_OF:
                self._u[_U_OF[s.name]] = float(s.start)
        self._x = K.new_state(self._p, self._u, self._par["t_start_c"])
        self._es = ecu.new_state()
        self._ctr = np.zeros(1, dtype=np.int64)
        self._inputs = {s.name: float(s.start) for s in ins}

    def _settle_idle(self, max_s: float = 30.0) -> AeroState:
        """Start from rest (engine_on at t = 0) and run 4 s, longer (in steps of 0.5 s, up
        to ``max_s``) while the speed is more than 1 rpm from idle or still moving by more
        than 0.5 rpm per 0.5 s (soft idle gains approach it slowly; the reference's gains
        are there within 4 s): the settled idle, clock at 0."""
        self._set_rest()
        self._u[K.U_ENGINE_ON] = 1.0
        self._inputs["engine_on"] = 1.0
        self._advance(round(4.0 / self.dt_s))
        t = 4.0
        n, last = float(self._x[K.X_WE]) / K.RPM, math.inf
        while (abs(n - self.ecu_params.idle_rpm) > 1.0 or abs(n - last) > 0.5) and t < max_s:
            self._advance(round(0.5 / self.dt_s))
            t += 0.5
            n, last = float(self._x[K.X_WE]) / K.RPM, n
        if abs(n - self.ecu_params.idle_rpm) > 25.0:
            raise PlantError(f"{self.name}: no settled idle after {t:g} s ({n:.0f} rpm)")
        self._es[ecu.E_NEXT_T] -= float(self._ctr[0]) * self.dt_s
        self._ctr[0] = 0
        return self.snapshot()

    def step(self, dt_s: float) -> None:
        n = self.base_steps(dt_s)
        if n:
            self._advance(n)

    def _advance(self, n: int) -> None:
        run(
            n,
            self._x,
            self._u,
            self._p,
            self._flat,
            self._index,
            self._es,
            self._c,
            self._eflat,
            self._eindex,
            self._ctr,
            self.dt_s,
        )
        if not (math.isfinite(self._x[K.X_WE]) and math.isfinite(self._x[K.X_WP])):
            raise PlantError(f"{self.name} diverged at t={self.time_s:.3f} s (non-finite state)")

    @property
    def time_s(self) -> float:
        return float(self._ctr[0]) * self.dt_s

    # -- values -----------------------------------------------------------------------------
    def get(self, names: Iterable[str] | None = None) -> dict[str, float]:
        y = self._y
        K.outputs(self._x, self._u, self._p, self._flat, self._index, y)
        out = dict(zip(K.Y_NAMES, y.tolist(), strict=True))
        out["ecu_mode"] = float(self._es[ecu.E_MODE])
        out["pid_out_pct"] = float(self._es[ecu.E_PID])
        if names is None:
            return out
        res: dict[str, float] = {}
        for name in names:
            sig = self.signal(name)
            if sig.causality == "output":
                res[name] = out[name]
            elif sig.causality == "input":
                res[name] = self._inputs[name]
            else:
                res[name] = self._par[name]
        return res

    def set(self, values: Mapping[str, float | str]) -> SetReport:
        vals, clamped = self.validate_inputs(values, "input")
        report = SetReport(clamped=clamped)
        for name, v in vals.items():
            if self.safe and name in _DEMANDS:
                report.ignored.append(name)
                continue
            self._inputs[name] = v
            if name in _U_OF:
                self._u[_U_OF[name]] = v
            else:
                self._c[_C_OF[name]] = v
        return report

    # -- safe state -------------------------------------------------------------------------
    def safe_state(self) -> None:
        self._u[K.U_SAFE] = 1.0

    def clear_safe_state(self) -> None:
        if self.safe:
            for name in ("engine_on", "fuel_cmd_pct"):
                self._inputs[name] = 0.0
                self._u[_U_OF[name]] = 0.0
            self._x[K.X_ON_PREV] = 0.0  # the switch is off now: the next engine_on is an edge
            self._u[K.U_SAFE] = 0.0

    @property
    def safe(self) -> bool:
        return bool(self._u[K.U_SAFE] > 0.5)

    # -- optional ---------------------------------------------------------------------------
    def snapshot(self) -> AeroState:
        arrays = {n: getattr(self, f"_{n}").copy() for n in _ARRAYS}
        return AeroState(arrays, dict(self._inputs), dict(self._par))

    def restore(self, state: Any) -> None:
        if not isinstance(state, AeroState):
            raise ConfigError(
                f"restore: expected an AeroState snapshot, got {type(state).__name__}", key="state"
            )
        self._load(state)

    def _load(self, state: AeroState) -> None:
        for n in _ARRAYS:
            setattr(self, f"_{n}", state.arrays[n].copy())
        self._inputs = dict(state.inputs)
        if state.params:
            self._par.update(state.params)

    def steady_state(self, inputs: Mapping[str, float]) -> dict[str, float]:
        """Equilibrium at the given inputs (see :func:`plant.models.aero.steady.steady_state`)."""
        from plant.models.aero.steady import steady_state

        return steady_state(inputs, self.params, self.ecu_params)

    # -- helpers ----------------------------------------------------------------------------
    @property
    def ecu_status(self) -> dict[str, float]:
        """ECU internals: integrator, derivative, enable latch, fuel limiter active."""
        es = self._es
        return {
            "integrator_pct": float(es[ecu.E_I]),
            "derivative_pct": float(es[ecu.E_D]),
            "enabled": float(es[ecu.E_ENABLED]),
            "fuel_limited": float(es[ecu.E_LIMIT]),
        }


def _label_values(calibration: Any) -> dict[str, float]:
    """Scalar label values of a CalibrationData or a calibration file."""
    from pathlib import Path

    from plant.ecu.caldata import CalibrationData

    if isinstance(calibration, str | Path):
        from plant.ecu.formats import load_file

        calibration = load_file(calibration)
    if not isinstance(calibration, CalibrationData):
        raise ConfigError(
            f"{NAME}: calibration must be a CalibrationData or a file, got "
            f"{type(calibration).__name__}",
            key="calibration",
        )
    return {n: calibration.value(n) for n in calibration.names()}


def make(name: str = NAME, **options: Any) -> AeroDieselPlant:
    """Registry factory: ``get_plant("aero-diesel", **options)`` (options of the class)."""
    if name != NAME:
        raise ConfigError(f"plant.models.aero makes {NAME!r}, not {name!r}", key="name")
    return AeroDieselPlant(**options)
