"""What the turbojet and the two-shaft gas turbine share (one copy for both).

- Kernel helpers (numba, ``@njit(cache=True)`` with the same fast-math flags as the
  kernels): the elliptic compressor-map speed line, the RK4 work arrays, stage and update,
  and the state check. The right-hand sides and the ``advance`` loops stay in each model:
  their physics and their stability checks differ.
- The parameter vector: defaults, overrides, positivity, the map's derived coefficient.
- :class:`TurbinePlant`: the engine as a plant, inputs by name clamped to their range,
  whole RK4 steps with the remainder carried over, the spool-acceleration output.
- :class:`TurbineFamilyModel`: engine + controller behind :class:`plant.family.PlantModel`,
  the controller ticking every whole number of base steps, internal or external commands,
  demands ignored while the safe state is latched.
- :func:`hil_stats`: the figures of a HIL run over the rig link.
- :func:`refresh_caches`: the models compile these helpers in, so their numba caches are
  dropped when this file is newer (numba itself only watches a function's own file).
"""

from __future__ import annotations

import abc
import math
from collections.abc import Iterable, Mapping, Sequence
from types import ModuleType
from typing import Any

import numpy as np
from numba import njit

from plant.errors import ConfigError, PlantError, SignalError
from plant.family import PlantModel, PlantSignal, SetReport
from plant.numba_cache import drop_stale_caches
from plant.rig import HilResult

#: Fast-math flags of the kernels: everything but "no NaN / no inf", so the instability check
#: (non-finite states) still works.
FAST = {"nsz", "arcp", "contract", "afn", "reassoc"}

R_GAS = 287.0
T_STD = 288.15
P_STD = 101325.0

_caches_checked: set[str] = set()


def refresh_caches(module: str) -> int:
    """Once per process and model module: drop its numba caches that are older than this
    file or its own (they compile in the helpers below); the number dropped. The models call
    it from ``make_params``, which every use of a kernel needs first."""
    if module in _caches_checked:
        return 0
    _caches_checked.add(module)
    return drop_stale_caches({module: (__name__,)})


# --- kernel helpers ----------------------------------------------------------------------------
@njit(cache=True, fastmath=FAST)
def map_flow(phi_c, b, a, psi):
    """Flow coefficient and surge flag on a speed line of the elliptic compressor map.

    Below the surge line (head coefficient ``psi < a``) the flow follows the ellipse through
    ``phi_c`` with half-width ``b``; at or above it the flow is held at ``phi_c`` and the
    surge flag is 1.
    """
    if psi < a:
        return phi_c + b * math.sqrt(max(1.0 - (psi / a) ** 2, 0.0)), 0.0
    return phi_c, 1.0


@njit(cache=True, fastmath=FAST)
def states_bad(x, n):
    """True when one of the first ``n`` states is non-finite or not positive."""
    for i in range(n):  # noqa: SIM110 (numba: no any() over a generator)
        if not math.isfinite(x[i]) or x[i] <= 0.0:
            return True
    return False


@njit(cache=True, fastmath=FAST)
def rk4_buffers(n):
    """Work arrays of an RK4 step over ``n`` states: k1, k2, k3, k4 and the trial state."""
    return np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n)


@njit(cache=True, fastmath=FAST)
def rk4_stage(xt, x, c, k):
    """Trial state of an RK4 stage: ``xt = x + c k``."""
    for i in range(x.shape[0]):
        xt[i] = x[i] + c * k[i]


@njit(cache=True, fastmath=FAST)
def rk4_update(x, h, k1, k2, k3, k4):
    """The RK4 step: ``x += h/6 (k1 + 2 k2 + 2 k3 + k4)``."""
    for i in range(x.shape[0]):
        x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


def check_step_error(what: str, bad: int, time_s: float, h: float, detail: str) -> None:
    """Raise :class:`PlantError` when ``advance`` reported substep ``bad`` (1-based) unstable.

    ``what`` names the engine ("turbojet"), ``detail`` says what went wrong and what to do.
    """
    if bad:
        raise PlantError(
            f"{what} integration unstable at t = {time_s + bad * h:.4f} s (RK4 step "
            f"h = {h * 1e3:g} ms): {detail}"
        )


# --- parameter vector --------------------------------------------------------------------------
def parameter_dict(
    what: str,
    names: Sequence[str],
    defaults: Mapping[str, float],
    overrides: Mapping[str, float],
    positive: Iterable[str],
) -> dict[str, float]:
    """``defaults`` with ``overrides`` (floats), the ``positive`` entries checked.

    Raises
    ------
    ConfigError
        An override not in ``names``, or a ``positive`` entry that is not > 0.
    """
    bad = sorted(set(overrides) - set(names))
    if bad:
        raise ConfigError(
            f"unknown {what} parameter(s) {', '.join(bad)}; known: {', '.join(names)}",
            key=bad[0],
        )
    d = dict(defaults)
    d.update({k: float(v) for k, v in overrides.items()})
    for k in positive:
        if not d[k] > 0.0:
            raise ConfigError(f"{what} parameter {k} must be > 0, got {d[k]}", key=k)
    return d


def map_ellipse_a(phi_c: float, b_map: float) -> float:
    """The map's surge-line head coefficient: the ellipse passes through flow 1 at head 1."""
    return 1.0 / math.sqrt(1.0 - ((1.0 - phi_c) / b_map) ** 2)


def parameter_vector(d: Mapping[str, float], names: Sequence[str]) -> np.ndarray:
    """The kernel's parameter vector (``float64``, in the order of ``names``)."""
    return np.array([d[n] for n in names], dtype=np.float64)


# --- the engine as a plant ---------------------------------------------------------------------
class TurbinePlant(abc.ABC):
    """A turbine engine's kernel behind named inputs and outputs.

    Subclasses set the class attributes and implement :meth:`_apply` (inputs by name into
    the kernel's input vector ``u``) and ``reset``. The kernel module provides ``N_X``,
    ``N_Y``, ``OUTPUTS``, ``advance``, ``outputs`` and ``check_step_error``; state 0..4 of
    ``x`` has the (first) spool speed at index 4.
    """

    #: Registry name.
    name: str
    #: The engine in messages, as adjective ("gas-turbine input ...") and noun.
    label: str
    noun: str
    #: Input signals: name -> (unit, low, high, default).
    INPUTS: dict[str, tuple[str, float, float, float]]
    #: Inputs that take NaN (= not set) besides finite values.
    NAN_INPUTS: frozenset[str] = frozenset()
    #: The kernel module.
    kernel: ModuleType
    #: Output index of the spool acceleration (%/s) and parameter index of the design speed.
    NDOT_OUT: int
    SPEED_DESIGN: int
    #: Largest integration step (s).
    MAX_STEP_S: float

    def __init__(self, config: Any, u: np.ndarray) -> None:
        self.config = config
        if not 1e-5 <= self.config.h <= self.MAX_STEP_S:
            raise ConfigError(
                f"{self.label} step must be 0.01 .. {self.MAX_STEP_S * 1e3:g} ms, "
                f"got {self.config.h}"
            )
        self.p = self.config.params()
        self.x = np.zeros(self.kernel.N_X)
        self.u = u
        self.y = np.zeros(self.kernel.N_Y)
        self.time_s = 0.0
        self.inputs: dict[str, float] = {k: v[3] for k, v in self.INPUTS.items()}
        self._carry = 0.0

    def _restart(self, x: np.ndarray) -> None:
        """State ``x`` at time 0, inputs at their defaults (``reset``'s first half)."""
        self.x[:] = x
        self.time_s = 0.0
        self._carry = 0.0
        self.inputs = {k: v[3] for k, v in self.INPUTS.items()}

    def _started(self) -> dict[str, float]:
        """Inputs applied, outputs at rest (``reset``'s second half)."""
        self._apply()
        self.kernel.outputs(self.x, self.u, self.p, self.y)
        self.y[self.NDOT_OUT] = 0.0
        return self.outputs()

    @abc.abstractmethod
    def _apply(self) -> None:
        """The named inputs into the kernel's input vector ``u``."""

    def set_inputs(self, values: Mapping[str, float]) -> None:
        """Set inputs by name (unknown names raise, values are clamped to their range)."""
        for k, v in values.items():
            if k not in self.INPUTS:
                raise SignalError(
                    f"{self.noun} has no input {k!r}; inputs: {', '.join(self.INPUTS)}", signal=k
                )
            v = float(v)
            if k in self.NAN_INPUTS and math.isnan(v):
                self.inputs[k] = v
                continue
            if not math.isfinite(v):
                raise SignalError(f"{self.label} input {k} must be finite, got {v}", signal=k)
            lo, hi = self.INPUTS[k][1], self.INPUTS[k][2]
            self.inputs[k] = min(max(v, lo), hi)
        self._apply()

    def step(self, dt: float, inputs: Mapping[str, float] | None = None) -> dict[str, float]:
        """Advance ``dt`` seconds (whole RK4 steps; a remainder carries over)."""
        if inputs:
            self.set_inputs(inputs)
        km = self.kernel
        h = self.config.h
        total = dt + self._carry
        nsub = int(total / h + 1e-9)
        self._carry = total - nsub * h
        n0 = self.x[4]
        bad = km.advance(self.x, self.u, self.p, h, nsub)
        km.check_step_error(bad, self.time_s, h)
        self.time_s += nsub * h
        km.outputs(self.x, self.u, self.p, self.y)
        if nsub:
            self.y[self.NDOT_OUT] = (
                100.0 * (self.x[4] - n0) / self.p[self.SPEED_DESIGN] / (nsub * h)
            )
        return self.outputs()

    def outputs(self) -> dict[str, float]:
        """Current outputs by name."""
        return dict(zip(self.kernel.OUTPUTS, self.y.tolist(), strict=True))


# --- engine + controller as a family plant -----------------------------------------------------
def output_signals(
    names: Iterable[str], units: Mapping[str, str], ranges: Mapping[str, tuple[float, float]]
) -> list[PlantSignal]:
    """The kernel's outputs as family signals (description: the name in words)."""
    return [PlantSignal(n, units[n], *ranges[n], "output", n.replace("_", " ")) for n in names]


class TurbineFamilyModel(PlantModel):
    """A turbine engine (a :class:`TurbinePlant` in ``engine``) and its controller as a
    family plant.

    The engine integrates at its fixed step; the controller ticks every ``_per`` base steps
    (:meth:`_control`). With the parameter ``ecu_internal`` at 0 the commands come from the
    external inputs instead (:meth:`_external_cmd`), unless the safe state is latched; then
    the internal controller is in charge and the inputs in :attr:`SAFE_LOCKED` are ignored.

    Subclasses build ``engine``, the controller and ``_rate`` / ``_per`` and call
    :meth:`_finish_init`; they implement :meth:`_make_signals`, :meth:`_control`,
    :meth:`_external_cmd`, :meth:`_push` (command and inputs to the engine),
    :meth:`_extra_outputs`, ``reset``, the safe state and ``steady_state``.
    """

    #: Demands a latched safe state ignores.
    SAFE_LOCKED: tuple[str, ...] = ()

    engine: TurbinePlant
    _rate: float
    _per: int
    _cmd: Any

    def _finish_init(self) -> None:
        """Signals, parameters at their start values, reset."""
        self._signals = self._make_signals()
        self._params = {s.name: float(s.start or 0.0) for s in self.parameters()}
        self._safe = False
        self.reset()

    @abc.abstractmethod
    def _make_signals(self) -> tuple[PlantSignal, ...]:
        """Every signal of the plant."""

    @abc.abstractmethod
    def _control(self, y: dict[str, float]) -> Any:
        """One controller tick on the engine outputs ``y``; the command."""

    @abc.abstractmethod
    def _external_cmd(self) -> Any:
        """The command from the external inputs."""

    @abc.abstractmethod
    def _push(self) -> None:
        """The command and the inputs to the engine."""

    @abc.abstractmethod
    def _extra_outputs(self, y: dict[str, float]) -> None:
        """Add the controller's outputs to the engine outputs ``y``."""

    def _set_params(self, params: Mapping[str, float]) -> dict[str, float]:
        """Validate and take parameters (``reset``); all parameters now."""
        vals, _ = self.validate_inputs(params, "parameter")
        self._params.update(vals)
        return self._params

    def _restarted(self) -> None:
        """Time 0, safe state clear, engine inputs pushed (``reset``'s end)."""
        self._k = 0
        self._safe = False
        self._push()

    def _inputs_changed(self, vals: Mapping[str, float]) -> None:
        """Hook after :meth:`set` took ``vals`` (e.g. gains into the controller)."""

    def signals(self) -> tuple[PlantSignal, ...]:
        return self._signals

    @property
    def model_rate_hz(self) -> float:
        return self._rate

    @property
    def control_rate_hz(self) -> float:
        return self._rate / self._per

    @property
    def time_s(self) -> float:
        return self._k / self._rate

    @property
    def safe(self) -> bool:
        return self._safe

    def _tick(self) -> None:
        cmd = self._control(self.engine.outputs())
        internal = self._params["ecu_internal"] > 0.5 or self._safe
        self._cmd = cmd if internal else self._external_cmd()
        self._push()

    def step(self, dt_s: float) -> None:
        n = self.base_steps(dt_s)
        per = self._per
        h = self.engine.config.h
        while n > 0:
            if self._k % per == 0:
                self._tick()
            chunk = min(n, per - self._k % per)
            self.engine.step(chunk * h)
            self._k += chunk
            n -= chunk

    def get(self, names: Iterable[str] | None = None) -> dict[str, float]:
        y = self.engine.outputs()
        self._extra_outputs(y)
        if names is None:
            return y
        out = {}
        for n in names:
            s = self.signal(n)
            src = {"output": y, "input": self._inputs, "parameter": self._params}[s.causality]
            out[n] = src[n]
        return out

    def set(self, values: Mapping[str, float | str]) -> SetReport:
        vals, clamped = self.validate_inputs(values)
        rep = SetReport(clamped=clamped)
        if self._safe:
            for k in self.SAFE_LOCKED:
                if k in vals:
                    vals.pop(k)
                    rep.ignored.append(k)
        self._inputs.update(vals)
        self._inputs_changed(vals)
        if self._params["ecu_internal"] <= 0.5 and not self._safe:
            self._cmd = self._external_cmd()
        self._push()
        return rep


def hil_stats(res: HilResult, trace: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """Figures of a HIL run (``res``: :func:`plant.rig.run_hil`'s result; ``trace`` with
    ``time_s`` and ``meas_time_s``): the served engine, the overruns, the wall time and how
    far the newest measurement lagged behind the controller's tick at most."""
    lag = trace["time_s"] - trace["meas_time_s"]
    return {
        "engine": res.engine,
        "overrun_count": res.overrun_count,
        "wall_s": res.wall_s,
        "engine_behind_max_s": float(lag.max()),
    }
