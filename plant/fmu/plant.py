"""Any FMI 2.0 FMU as a plant of the family, and behind the plant server.

:class:`FmuPlant` is a :class:`plant.family.PlantModel`: co-simulation FMUs are stepped at a
fixed communication step (default: the FMU's default experiment step, else 1 ms), model
exchange FMUs through FMPy's CVode between communication points. Its signals come from the
**signal map** (``[plant.signals]`` of a campaign, ``--map`` of ``calibrate plant serve``):

* ``nox_g_h = "NOx_emission"``: project signal -> FMU variable; the variable's causality
  decides the side (output: a measurement, input: a demand);
* ``speed_rpm = { input = "n_dyno_set", output = "n_engine" }``: both sides.

The demand side of a project signal is named as in the diesel plant: ``speed_rpm`` ->
``dyno_speed_rpm``, ``torque_nm`` -> ``torque_demand_nm``, ``pedal_pct`` ->
``pedal_demand_pct``, a calibration factor -> ``override_<factor>``, anything else keeps its
name (``demand_<name>`` if it is also an output). Units are checked: a project signal with
a unit (``plant.signals``) must map to an FMU variable with the same unit or none. Without a
map every FMU input and output with a snake_case name is a signal under its own name.

:meth:`FmuPlant.steady_state` simulates to a steady window. :class:`ServedFmu` adapts the plant
to the server's bench API (``set_inputs`` with dyno modes and overrides, ``measured``,
``step(n)``); an FMU that fails during a step puts it in the latched safe state with NaN
measurements instead of stopping the server.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from plant import signals as project_signals
from plant.errors import ConfigError, OperatingPointError, PlantError
from plant.family import NAME_RE, PlantModel, PlantSignal, SetReport
from plant.fmu.description import FmuModel, Variable, open_fmu
from plant.fmu.errors import FmuStepError
from plant.fmu.instance import FmuInstance

log = logging.getLogger(__name__)

DEMAND_NAMES = {
    "speed_rpm": "dyno_speed_rpm",
    "torque_nm": "torque_demand_nm",
    "pedal_pct": "pedal_demand_pct",
}
#: Unit spellings that mean the same (FMU tools differ): canonical -> aliases.
UNIT_ALIASES = {
    "Nm": ("N.m", "N*m", "N m"),
    "rpm": ("1/min", "r/min", "rev/min"),
    "degC": ("°C", "degC", "C"),
    "%": ("percent",),
    "kg/h": ("kg/hr",),
    "s": ("sec",),
}
_CANON = {a: k for k, al in UNIT_ALIASES.items() for a in (*al, k)}
BIG = 1e12


def same_unit(a: str, b: str) -> bool:
    return _CANON.get(a, a) == _CANON.get(b, b)


def demand_name(signal: str, also_output: bool) -> str:
    if signal in DEMAND_NAMES:
        return DEMAND_NAMES[signal]
    if signal in project_signals.FACTORS:
        return f"override_{signal}"
    return f"demand_{signal}" if also_output else signal


@dataclass(frozen=True)
class Mapped:
    """One family signal and the FMU variable behind it."""

    signal: PlantSignal
    variable: Variable


def _check_unit(sig: str, var: Variable) -> None:
    known = project_signals.BY_NAME.get(sig)
    unit = known.unit if known is not None else ""
    if unit in ("", "-") or not var.unit:
        return
    if not same_unit(unit, var.unit):
        raise ConfigError(
            f"[plant.signals] {sig}: FMU variable {var.name!r} is in {var.unit!r}, the signal "
            f"{sig} is in {unit!r}",
            key=sig,
        )


def _family_signal(name: str, var: Variable, causality: str, project: str | None) -> PlantSignal:
    known = project_signals.BY_NAME.get(project or name)
    lo, hi = (known.low, known.high) if known is not None else (-BIG, BIG)
    unit = (known.unit if known is not None else "") or var.unit or "-"
    return PlantSignal(
        name,
        unit,
        lo,
        hi,
        causality,  # type: ignore[arg-type]
        description=var.description or f"FMU variable {var.name}",
        start=var.start,
    )


def build_signal_map(
    model: FmuModel, mapping: Mapping[str, Any] | None
) -> tuple[dict[str, Mapped], dict[str, Mapped]]:
    """(inputs, outputs) by family signal name (see the module docstring)."""
    ins: dict[str, Mapped] = {}
    outs: dict[str, Mapped] = {}
    if not mapping:
        for v in model.variables.values():
            if v.causality in ("input", "output") and NAME_RE.match(v.name) and v.type != "String":
                table = ins if v.causality == "input" else outs
                table[v.name] = Mapped(_family_signal(v.name, v, v.causality, None), v)
        return ins, outs
    for sig, target in mapping.items():
        if isinstance(target, str):
            var = model.variable(target)
            sides = {"input" if var.causality in ("input", "parameter") else "output": target}
        elif isinstance(target, Mapping) and target and set(target) <= {"input", "output"}:
            sides = {k: str(v) for k, v in target.items()}
        else:
            raise ConfigError(
                f"[plant.signals] {sig}: give an FMU variable name or "
                '{ input = "...", output = "..." }',
                key=sig,
            )
        for side, vname in sides.items():
            var = model.variable(vname)
            ok = ("input",) if side == "input" else ("output", "local")
            if var.causality not in ok:
                raise ConfigError(
                    f"[plant.signals] {sig}: FMU variable {vname!r} is {var.causality}, not "
                    f"{' or '.join(ok)}",
                    key=sig,
                )
            if var.type == "String":
                raise ConfigError(f"[plant.signals] {sig}: {vname!r} is a String", key=sig)
            _check_unit(sig, var)
            if side == "input":
                name = demand_name(sig, "output" in sides)
                ins[name] = Mapped(_family_signal(name, var, "input", sig), var)
            else:
                outs[sig] = Mapped(_family_signal(sig, var, "output", sig), var)
    return ins, outs


class FmuPlant(PlantModel):
    """An FMU as a plant (see the module docstring).

    Parameters
    ----------
    path : str or Path
        The ``.fmu`` file.
    signals : mapping, optional
        The signal map.
    start : mapping of str to float, optional
        FMU variable -> start value (parameters and inputs), applied at every reset.
    step_s : float, optional
        Communication step.
    kind : {"cs", "me"}, optional
    time_limit_s : float, optional
        Wall-time limit of one FMU call (see :class:`plant.fmu.instance.FmuInstance`).
    safe : mapping of str to float, optional
        Family input -> value applied in the safe state (default: the inputs' start values).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        signals: Mapping[str, Any] | None = None,
        start: Mapping[str, float] | None = None,
        step_s: float | None = None,
        kind: str | None = None,
        time_limit_s: float | None = None,
        safe: Mapping[str, float] | None = None,
    ) -> None:
        self.model = open_fmu(path)
        try:
            self.name = f"fmu:{Path(path).stem}"
            self.description = f"FMU {Path(path).name} ({self.model.name})"
            self.kind = self.model.default_kind(kind)
            de = self.model.default_experiment
            h = step_s if step_s is not None else (de["step_size"] or 1e-3)
            if not (isinstance(h, int | float) and math.isfinite(h) and h > 0):
                raise ConfigError(f"FMU step_s {h!r} must be a positive number", key="step_s")
            self.h = float(h)
            self.start_values = {k: float(v) for k, v in (start or {}).items()}
            for k in self.start_values:
                self.model.variable(k)
            self.time_limit_s = time_limit_s
            self.ins, self.outs = build_signal_map(self.model, signals)
            self.params = {
                v.name: Mapped(_family_signal(v.name, v, "parameter", None), v)
                for v in self.model.by_causality("parameter")
                if NAME_RE.match(v.name) and v.name not in self.ins and v.name not in self.outs
            }
            self._signals = tuple(
                m.signal for m in (*self.ins.values(), *self.outs.values(), *self.params.values())
            )
            self._by_name()  # duplicate names refused here
            self._out_vars = [m.variable.name for m in self.outs.values()]
            self.safe_values = dict(safe or {})
            self.validate_inputs(self.safe_values)
            self._params: dict[str, float] = {}
            self.inst: FmuInstance | None = None
            self.reset()
        except BaseException:
            self.model.close()
            raise

    # -- description ---------------------------------------------------------------------
    def signals(self) -> tuple[PlantSignal, ...]:
        return self._signals

    @property
    def model_rate_hz(self) -> float:
        return 1.0 / self.h

    @property
    def control_rate_hz(self) -> float:
        return 1.0 / self.h

    # -- lifecycle -----------------------------------------------------------------------
    def reset(self, **params: float) -> None:
        vals, _ = self.validate_inputs(params, "parameter")
        self._params.update(vals)
        if self.inst is not None:
            self.inst.close()
        self._inputs: dict[str, float] = {
            n: m.signal.start if m.signal.start is not None else 0.0 for n, m in self.ins.items()
        }
        self._safe = False
        self.failure: FmuStepError | None = None
        start = dict(self.start_values)
        start.update({self.params[n].variable.name: v for n, v in self._params.items()})
        self.inst = FmuInstance(
            self.model, kind=self.kind, step_size_s=self.h, time_limit_s=self.time_limit_s
        )
        self.inst.start(start)
        self._y = dict(zip(self.outs, self.inst.get(self._out_vars), strict=True))

    def step(self, dt_s: float) -> None:
        inst = self.inst
        if inst is None:
            raise PlantError(f"plant {self.name!r} is closed")
        for _ in range(self.base_steps(dt_s)):
            inst.do_step()
        self._y = dict(zip(self.outs, inst.get(self._out_vars), strict=True))

    @property
    def time_s(self) -> float:
        return self.inst.time_s if self.inst is not None else 0.0

    def get(self, names: Iterable[str] | None = None) -> dict[str, float]:
        if names is None:
            return dict(self._y)
        out: dict[str, float] = {}
        for n in names:
            sig = self.signal(n)
            if sig.causality == "output":
                out[n] = self._y[n]
            elif sig.causality == "input":
                out[n] = self._inputs[n]
            else:
                out[n] = self._params.get(n, sig.start if sig.start is not None else math.nan)
        return out

    def set(self, values: Mapping[str, float | str]) -> SetReport:
        vals, clamped = self.validate_inputs(values, "input")
        if self._safe:
            return SetReport(clamped=clamped, ignored=list(vals))
        self._apply(vals)
        return SetReport(clamped=clamped)

    def _apply(self, vals: Mapping[str, float]) -> None:
        if self.inst is None:
            raise PlantError(f"plant {self.name!r} is closed")
        self.inst.set({self.ins[n].variable.name: v for n, v in vals.items()})
        self._inputs.update(vals)

    # -- safe state ----------------------------------------------------------------------
    def safe_state(self) -> None:
        if not self._safe and self.failure is None:
            vals = {
                n: self.safe_values.get(n, m.signal.start if m.signal.start is not None else 0.0)
                for n, m in self.ins.items()
            }
            self._apply(self.validate_inputs(vals)[0])
        self._safe = True

    def clear_safe_state(self) -> None:
        if self.failure is not None:
            raise PlantError(f"{self.failure}; reset the plant to start the FMU again")
        self._safe = False

    @property
    def safe(self) -> bool:
        return self._safe

    # -- steady state --------------------------------------------------------------------
    def steady_state(
        self,
        inputs: Mapping[str, float],
        *,
        window_s: float = 1.0,
        rel_tol: float = 1e-4,
        abs_tol: float = 1e-6,
        max_s: float = 600.0,
    ) -> dict[str, float]:
        """Simulate with ``inputs`` held until every output is steady over ``window_s``.

        Steady: over the last window each output's range is within ``abs_tol + rel_tol *
        |mean|``. Returns the window means (plus ``settle_s``, the simulated time needed).

        Raises
        ------
        OperatingPointError
            Not steady within ``max_s`` (names the outputs still moving).
        """
        self.set(inputs)
        n = max(2, round(window_s / self.h))
        t_start = self.time_s
        buf = np.empty((n, len(self.outs)))
        names = list(self.outs)
        filled = 0
        moving = names
        while True:
            self.step(self.h)
            buf[filled % n] = [self._y[k] for k in names]
            filled += 1
            if filled >= n and filled % max(1, n // 10) == 0:
                lo, hi, mean = buf.min(axis=0), buf.max(axis=0), buf.mean(axis=0)
                moving = [
                    k
                    for k, a, b, m in zip(names, lo, hi, mean, strict=True)
                    if b - a > abs_tol + rel_tol * abs(m)
                ]
                if not moving:
                    out = dict(zip(names, mean.tolist(), strict=True))
                    out["settle_s"] = self.time_s - t_start
                    return out
            if self.time_s - t_start > max_s:
                raise OperatingPointError(
                    f"plant {self.name!r}: not steady after {max_s:g} s of simulation "
                    f"(still moving: {', '.join(moving)})"
                )

    def close(self) -> None:
        if self.inst is not None:
            self.inst.close()
            self.inst = None
        self.model.close()


class ServedFmu:
    """:class:`FmuPlant` with the bench API of :class:`plant.executive.Plant` that the plant
    server and ``PlantClient(inproc)`` use (set-points by dyno mode and overrides)."""

    def __init__(self, plant: FmuPlant) -> None:
        self.fmu = plant
        self.dt_s = plant.h
        self.model = plant.name
        self._fail_time: float | None = None
        self._offset = 0.0  # served time at the start of the current FMU instance
        self.failures: list[str] = []

    @property
    def time_s(self) -> float:
        if self._fail_time is not None:
            return self._fail_time
        return self._offset + self.fmu.time_s

    @property
    def safe(self) -> bool:
        return self.fmu.safe

    def reset(self, state: object = None) -> None:
        self.fmu.reset()
        self._fail_time = None
        self._offset = 0.0

    def set_inputs(self, **kw: Any) -> dict[str, list[str]]:
        vals: dict[str, float] = {}
        ignored: list[str] = []
        mode = kw.get("dyno_mode")
        if kw.get("dyno_value") is not None:
            key = "dyno_torque_nm" if mode == "torque" else "dyno_speed_rpm"
            vals[key] = kw["dyno_value"]
        for k, name in (
            ("torque_demand_nm", "torque_demand_nm"),
            ("pedal_pct", "pedal_demand_pct"),
        ):
            if kw.get(k) is not None:
                vals[name] = kw[k]
        for f, v in (kw.get("overrides") or {}).items():
            vals[f"override_{f}"] = v
        for k in ("vehicle_speed_demand_kmh", "engine_speed_rpm", "engine_torque_nm"):
            if kw.get(k) is not None:
                vals[k] = kw[k]
        known = {k: v for k, v in vals.items() if k in self.fmu.ins}
        ignored += [k for k in vals if k not in self.fmu.ins]
        report = self.fmu.set(known)
        return {"clamped": report.clamped, "ignored": ignored + report.ignored}

    def step(self, n: int = 1) -> dict[str, float]:
        if self.fmu.failure is None:
            t_before = self.time_s
            try:
                self.fmu.step(n * self.dt_s)
            except FmuStepError as exc:
                log.error("%s: plant in the safe state", exc)
                self._fail_time = t_before  # the server's time goes on from here
                self.fmu.failure = exc
                self.failures.append(str(exc))
                self.fmu.safe_state()
        if self._fail_time is not None:
            self._fail_time += n * self.dt_s
        return self.measured()

    def measured(self) -> dict[str, float]:
        if self.fmu.failure is not None:
            out = dict.fromkeys(self.fmu.outs, math.nan)
        else:
            out = self.fmu.get()
        out["time_s"] = self.time_s
        return out

    def enter_safe_state(self, fuel_ramp_s: float = 0.5) -> None:
        self.fmu.safe_state()

    def clear_safe_state(self) -> None:
        """Leave the safe state (the server's ARM). After a failed step the FMU instance is
        gone: a fresh one starts from the FMU's initial state, the served time going on;
        after fmi2Fatal (every instance of the FMU corrupted, FMI 2.0 section 2.1.3) none is:
        the plant stays in its safe state until the server is restarted."""
        failure = self.fmu.failure
        if failure is not None and failure.status == "fatal":
            log.error("%s: fmi2Fatal, the FMU is not used again; restart the server", failure)
            return
        if failure is not None:
            t = self.time_s
            log.warning("%s: arming starts a fresh FMU instance", self.fmu.failure)
            self.fmu.reset()
            self._offset, self._fail_time = t, None
        self.fmu.clear_safe_state()

    def stats(self) -> dict[str, Any]:
        return {
            "fmu": str(self.fmu.model.path),
            "failure": str(self.fmu.failure) if self.fmu.failure else None,
            "failures": len(self.failures),
            "last_failure": self.failures[-1] if self.failures else None,
        }

    def close(self) -> None:
        self.fmu.close()


def _pairs(items: Iterable[str], what: str) -> list[tuple[str, str]]:
    out = []
    for item in items:
        key, sep, value = str(item).partition("=")
        if not key.strip() or not sep or not value.strip():
            raise ConfigError(f"{what} {item!r} must be NAME=VALUE", key=what)
        out.append((key.strip(), value.strip()))
    return out


def signal_map_from_pairs(model: FmuModel, items: Iterable[str]) -> dict[str, Any]:
    """``--map SIGNAL=VARIABLE`` items as a signal map (a signal given twice: both sides)."""
    mapping: dict[str, Any] = {}
    for sig, var in _pairs(items, "--map"):
        side = "input" if model.variable(var).causality == "input" else "output"
        entry = mapping.setdefault(sig, {})
        if side in entry:
            raise ConfigError(f"--map {sig}: two {side} variables ({entry[side]}, {var})", key=sig)
        entry[side] = var
    return mapping


#: A served FMU's calls run with a time limit (a step that never returns would stop the whole
#: server, its watchdog included): this many seconds of wall time, or 200 communication steps
#: if more (a model at 200 times slower than real time is not a bench plant).
SERVE_CALL_LIMIT_S = 2.0


def serve_call_limit(step_s: float) -> float:
    """Wall-time limit of one FMU call of a served FMU with communication step ``step_s``."""
    return max(SERVE_CALL_LIMIT_S, 200.0 * step_s)


def served_from_args(
    path: str, maps: Iterable[str], starts: Iterable[str], step_s: float | None
) -> ServedFmu:
    """The plant of ``calibrate plant serve --fmu`` (``--map``, ``--fmu-start`` items); its
    FMU calls are time-limited (:func:`serve_call_limit`)."""
    start: dict[str, float] = {}
    for k, v in _pairs(starts, "--fmu-start"):
        try:
            start[k] = float(v)
        except ValueError:
            raise ConfigError(f"--fmu-start {k}={v}: not a number", key=k) from None
    probe = open_fmu(path)
    try:
        mapping = signal_map_from_pairs(probe, maps)
        h = step_s if step_s is not None else probe.default_experiment["step_size"]
    finally:
        probe.close()
    try:
        limit = serve_call_limit(float(h or 1e-3))
    except (TypeError, ValueError):
        limit = SERVE_CALL_LIMIT_S  # FmuPlant names the bad step below
    plant = FmuPlant(path, signals=mapping or None, start=start, step_s=step_s, time_limit_s=limit)
    return ServedFmu(plant) if mapping else ServedOwnLayout(plant)


class ServedOwnLayout(ServedFmu):
    """An FMU served without a signal map: its own stream layout (its outputs) and set-points
    by input name, as :class:`plant.link.served.ServedPlant` serves a family plant; a failing
    step latches the safe state as in :class:`ServedFmu`."""

    def __init__(self, plant: FmuPlant) -> None:
        super().__init__(plant)
        self.stream_signals: tuple[str, ...] = tuple(plant.outs)
        self.setpoint_names: tuple[str, ...] = tuple(plant.ins)
        self.signal_ranges = {s.name: (s.min, s.max) for s in plant.signals()}

    def set_inputs(self, **kw: Any) -> dict[str, list[str]]:
        overrides = dict(kw.pop("overrides", None) or {})
        kw.pop("clear_overrides", None)
        ignored = sorted(k for k, v in kw.items() if v is not None)
        report = self.fmu.set(overrides)
        return {"clamped": report.clamped, "ignored": ignored + report.ignored}
