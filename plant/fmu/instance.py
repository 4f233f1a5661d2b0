"""One running FMU instance with the FMI 2.0 call sequence of the reference.

:class:`FmuInstance` wraps FMPy's ``FMU2Slave`` (co-simulation: the FMU's own solver) or
``FMU2Model`` (model exchange: FMPy's CVode or Euler solver between communication points, with
time, state and step events handled as in ``fmpy.simulation.simulateME``) behind one API:

1. :meth:`start`: load the library, ``fmi2Instantiate``, ``fmi2SetupExperiment``,
   ``fmi2SetReal``/... for the parameters and start values, ``fmi2EnterInitializationMode``,
   inputs, ``fmi2ExitInitializationMode``;
2. per communication step: :meth:`set` (inputs), :meth:`do_step` (``fmi2DoStep(t_k, h)``),
   :meth:`get` (outputs), with ``t_k = t0 + k*h`` for an integer ``k`` (no drift);
3. :meth:`close`: ``fmi2Terminate``, ``fmi2FreeInstance``, unload.

A status worse than fmi2Warning raises :class:`~plant.fmu.errors.FmuStepError`; fmi2Discard
with ``fmi2Terminated`` raises :class:`~plant.fmu.errors.FmuTerminated` (a clean stop). With
``time_limit_s`` every FMU call runs on the instance's worker thread and a call that does not
return in time raises :class:`~plant.fmu.errors.FmuTimeout`; the instance is then abandoned
(its library is never called again; the stuck thread is a daemon).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from plant.errors import ConfigError, SignalError
from plant.fmu.description import FmuModel, Kind
from plant.fmu.errors import FmuStepError, FmuTerminated, FmuTimeout

log = logging.getLogger(__name__)

STATUS = {0: "ok", 1: "warning", 2: "discard", 3: "error", 4: "fatal", 5: "pending"}
SETTABLE_START = ("parameter", "input")


#: Failed pythonfmu instances that are never freed (see :meth:`FmuInstance.close`).
_LEAKED: list[Any] = []


def _pythonfmu(model: FmuModel) -> bool:
    return str(model.description.generationTool or "").startswith("PythonFMU")


class _NoInput:
    """FMPy's solvers call ``input.apply(t)``; inputs are set by :meth:`FmuInstance.set`."""

    def apply(
        self, time: float, continuous: bool = True, discrete: bool = True, after_event: bool = False
    ) -> None:
        return None

    def nextEvent(self, time: float) -> float:
        return math.inf


class _Worker:
    """One thread that runs the instance's FMU calls so that a call can be timed out."""

    def __init__(self, name: str) -> None:
        self._jobs: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._loop, name=f"fmu-{name}", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            fn, args, box, done = job
            try:
                box.append((True, fn(*args)))
            except BaseException as exc:  # handed to the caller
                box.append((False, exc))
            done.set()

    def call(
        self, fn: Callable[..., Any], args: tuple[Any, ...], limit_s: float
    ) -> tuple[bool, Any]:
        box: list[tuple[bool, Any]] = []
        done = threading.Event()
        self._jobs.put((fn, args, box, done))
        if not done.wait(limit_s):
            return False, None
        return True, box[0]

    def stop(self, timeout_s: float = 5.0) -> None:
        self._jobs.put(None)
        self._thread.join(timeout_s)


class FmuInstance:
    """A co-simulation or model-exchange instance of an :class:`FmuModel`.

    Parameters
    ----------
    model : FmuModel
    name : str, optional
        Instance name (default: the model name).
    kind : {"cs", "me"}, optional
        Default co-simulation when offered.
    step_size_s : float
        Communication step ``h``.
    start_time_s : float
    tolerance : float, optional
        Passed to ``fmi2SetupExperiment`` and to CVode.
    solver : {"CVode", "Euler"}
        Model exchange only.
    call_logger : callable, optional
        Gets one string per FMI call (FMPy's ``fmiCallLogger`` format).
    time_limit_s : float, optional
        Wall-time limit of every FMU call after the initialisation.
    start_limit_s : float, optional
        With ``time_limit_s``: the limit of loading, instantiation and initialisation
        (default: the larger of 60 s and ten times ``time_limit_s``; a pythonfmu FMU imports
        its Python code there).
    """

    def __init__(
        self,
        model: FmuModel,
        *,
        name: str | None = None,
        kind: str | None = None,
        step_size_s: float,
        start_time_s: float = 0.0,
        tolerance: float | None = None,
        solver: str = "CVode",
        call_logger: Callable[[str], None] | None = None,
        time_limit_s: float | None = None,
        start_limit_s: float | None = None,
    ) -> None:
        if not (math.isfinite(step_size_s) and step_size_s > 0):
            raise ConfigError(f"FMU step size {step_size_s} must be positive", key="step_size_s")
        if time_limit_s is not None and not time_limit_s > 0:
            raise ConfigError(f"FMU time limit {time_limit_s} must be positive", key="time_limit_s")
        if solver not in ("CVode", "Euler"):
            raise ConfigError(
                f"unknown model-exchange solver {solver!r}; valid: CVode, Euler", key="solver"
            )
        self.model = model
        self.kind: Kind = model.default_kind(kind)
        self.name = name or model.description.modelName
        self.h = float(step_size_s)
        self.t0 = float(start_time_s)
        self.tolerance = tolerance
        self.solver_name = solver
        self.call_logger = call_logger
        self.time_limit_s = time_limit_s
        if start_limit_s is None and time_limit_s is not None:
            start_limit_s = max(60.0, 10.0 * time_limit_s)
        self.start_limit_s = start_limit_s
        self._limit = time_limit_s  # the limit of the current call
        self.k = 0
        self.fmu: Any = None
        self._solver: Any = None
        self._worker: _Worker | None = None
        self._abandoned = False
        self._broken = False
        self._live = False
        self._inputs_changed = False
        self._next_event: float | None = None
        self._vr_cache: dict[tuple[str, ...], list[tuple[str, list[int], list[int]]]] = {}
        self._arrays: dict[tuple[str, ...], Any] = {}
        self._raw: Any = None

    # -- time --------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        """Current communication point ``t0 + k*h``."""
        return self.t0 + self.k * self.h

    # -- FMU calls ---------------------------------------------------------------------------
    def _call(self, function: str, fn: Callable[..., Any], *args: Any) -> Any:
        from fmpy.fmi1 import FMICallException

        if self._abandoned:
            raise FmuStepError(
                self.name, function, "abandoned", self.time_s, "an earlier call timed out"
            )
        try:
            if self._worker is None:
                return fn(*args)
            limit = self._limit
            finished, result = self._worker.call(fn, args, limit or math.inf)
            if not finished:
                self._abandoned = True
                self._live = False
                raise FmuTimeout(
                    self.name,
                    function,
                    "no return",
                    self.time_s,
                    f"no answer within {limit:g} s; instance abandoned",
                )
            ok, value = result
            if not ok:
                raise value
            return value
        except FMICallException as exc:
            if exc.status >= 3 and _pythonfmu(self.model):
                self._broken = True
            raise FmuStepError(
                self.name, function, STATUS.get(exc.status, str(exc.status)), self.time_s
            ) from None
        except (FmuStepError, ConfigError):
            raise
        except Exception as exc:  # FMPy raises plain Exception (e.g. instantiate -> NULL)
            raise FmuStepError(self.name, function, "exception", self.time_s, str(exc)) from None

    def start(
        self,
        start_values: Mapping[str, float] | None = None,
        inputs: Mapping[str, float] | None = None,
        stop_time_s: float | None = None,
    ) -> FmuInstance:
        """Instantiate, set up, set start values, initialise (steps 1-5 of the sequence)."""
        self._limit = self.start_limit_s
        try:
            return self._start(start_values, inputs, stop_time_s)
        finally:
            self._limit = self.time_limit_s

    def _start(
        self,
        start_values: Mapping[str, float] | None,
        inputs: Mapping[str, float] | None,
        stop_time_s: float | None,
    ) -> FmuInstance:
        from fmpy.fmi2 import FMU2Model, FMU2Slave

        start_values = dict(start_values or {})
        for n in list(start_values) + list(inputs or {}):
            self.model.variable(n)  # unknown names refused before any call
        cls = FMU2Slave if self.kind == "cs" else FMU2Model
        kw: dict[str, Any] = dict(
            guid=self.model.guid,
            unzipDirectory=str(self.model.unzip_dir),
            modelIdentifier=self.model.model_identifier(self.kind),
            instanceName=self.name,
        )
        if self.call_logger is not None:
            kw["fmiCallLogger"] = self.call_logger
        if self.time_limit_s is not None:
            self._worker = _Worker(self.name)
        self.fmu = self._call("load", lambda: cls(**kw))
        self._call("fmi2Instantiate", self.fmu.instantiate)
        self._live = True
        self._raw = None
        if self.call_logger is None and self._worker is None:
            # direct ctypes calls on the hot path (FMPy's wrappers allocate per call)
            fns = self.fmu._functions
            self._raw = (fns.get("fmi2DoStep"), fns["fmi2GetReal"], fns["fmi2SetReal"])
        self._call(
            "fmi2SetupExperiment",
            self.fmu.setupExperiment,
            self.tolerance,
            self.t0,
            stop_time_s,
        )
        early = {
            n: v
            for n, v in start_values.items()
            if self.model.variables[n].causality != "calculatedParameter"
        }
        self.set(early)
        self._call("fmi2EnterInitializationMode", self.fmu.enterInitializationMode)
        if inputs:
            self.set(inputs)
        self._call("fmi2ExitInitializationMode", self.fmu.exitInitializationMode)
        self.k = 0
        if self.kind == "me":
            self._init_me()
        return self

    def _init_me(self) -> None:
        self._event_iteration()
        self._call("fmi2EnterContinuousTimeMode", self.fmu.enterContinuousTimeMode)
        md = self.model.description
        args = dict(
            nx=int(md.numberOfContinuousStates or 0),
            nz=int(md.numberOfEventIndicators or 0),
            get_x=self.fmu.getContinuousStates,
            set_x=self.fmu.setContinuousStates,
            get_dx=self.fmu.getDerivatives,
            get_z=self.fmu.getEventIndicators,
            input=_NoInput(),
        )
        if self.solver_name == "Euler":
            from fmpy.simulation import ForwardEuler

            self._solver = ForwardEuler(**args)
        else:
            from fmpy.sundials import CVodeSolver

            self._solver = CVodeSolver(
                get_nominals=self.fmu.getNominalsOfContinuousStates,
                set_time=self.fmu.setTime,
                startTime=self.t0,
                maxStep=self.h,
                relativeTolerance=self.tolerance or 1e-6,
                **args,
            )

    def _event_iteration(self) -> None:
        needed, terminate = True, False
        while needed and not terminate:
            needed, terminate, _, _, defined, t_next = self._call(
                "fmi2NewDiscreteStates", self.fmu.newDiscreteStates
            )
        self._next_event = float(t_next) if defined else None
        if terminate:
            raise FmuTerminated(self.name, "fmi2NewDiscreteStates", "terminate", self.time_s)

    # -- values ------------------------------------------------------------------------------
    def _groups(self, names: Sequence[str]) -> list[tuple[str, list[int], list[int]]]:
        key = tuple(names)
        groups = self._vr_cache.get(key)
        if groups is None:
            by: dict[str, tuple[list[int], list[int]]] = {}
            for i, n in enumerate(names):
                v = self.model.variable(n)
                t = "Integer" if v.type == "Enumeration" else v.type
                if t == "String":
                    raise SignalError(
                        f"FMU variable {n!r} is a String; only numbers are exchanged", signal=n
                    )
                vrs, idx = by.setdefault(t, ([], []))
                vrs.append(v.value_reference)
                idx.append(i)
            groups = [(t, vrs, idx) for t, (vrs, idx) in by.items()]
            self._vr_cache[key] = groups
        return groups

    def _real_arrays(self, names: Sequence[str]) -> Any:
        """(vr array, value array, n) when every name is a Real and the fast path is on."""
        key = tuple(names)
        arr = self._arrays.get(key, False)
        if arr is False:
            from fmpy.fmi2 import fmi2Real, fmi2ValueReference

            groups = self._groups(names)
            arr = None
            if self._raw is not None and len(groups) == 1 and groups[0][0] == "Real":
                vrs = [self.model.variable(n).value_reference for n in names]
                arr = ((fmi2ValueReference * len(vrs))(*vrs), (fmi2Real * len(vrs))(), len(vrs))
            self._arrays[key] = arr
        return arr

    def _raw_status(self, function: str, status: int) -> None:
        if status > 1:
            if status >= 3 and _pythonfmu(self.model):
                self._broken = True
            raise FmuStepError(self.name, function, STATUS.get(status, str(status)), self.time_s)

    def set(self, values: Mapping[str, float]) -> None:
        """``fmi2SetReal`` / ``Integer`` / ``Boolean`` by variable name."""
        if not values:
            return
        names = list(values)
        vals = [float(values[n]) for n in names]
        for n, v in zip(names, vals, strict=True):
            if not math.isfinite(v):
                raise SignalError(f"FMU variable {n!r}: value {v} is not finite", signal=n)
        fast = self._real_arrays(names)
        if fast is not None:
            vr, val, n = fast
            val[:] = vals
            self._raw_status("fmi2SetReal", self._raw[2](self.fmu.component, vr, n, val))
            self._inputs_changed = True
            return
        for t, vrs, idx in self._groups(names):
            if t == "Real":
                self._call("fmi2SetReal", self.fmu.setReal, vrs, [vals[i] for i in idx])
            elif t == "Integer":
                self._call(
                    "fmi2SetInteger", self.fmu.setInteger, vrs, [round(vals[i]) for i in idx]
                )
            else:
                self._call(
                    "fmi2SetBoolean", self.fmu.setBoolean, vrs, [vals[i] != 0.0 for i in idx]
                )
        self._inputs_changed = True

    def get(self, names: Sequence[str]) -> list[float]:
        """Values of ``names`` as floats (Booleans as 0/1)."""
        fast = self._real_arrays(names)
        if fast is not None:
            vr, val, n = fast
            self._raw_status("fmi2GetReal", self._raw[1](self.fmu.component, vr, n, val))
            return val[:]
        out = [0.0] * len(names)
        for t, vrs, idx in self._groups(names):
            fn = {
                "Real": self.fmu.getReal,
                "Integer": self.fmu.getInteger,
                "Boolean": self.fmu.getBoolean,
            }[t]
            for i, v in zip(idx, self._call(f"fmi2Get{t}", fn, vrs), strict=True):
                out[i] = float(v)
        return out

    def get_dict(self, names: Iterable[str]) -> dict[str, float]:
        names = list(names)
        return dict(zip(names, self.get(names), strict=True))

    # -- stepping ----------------------------------------------------------------------------
    def do_step(self) -> float:
        """One communication step ``t_k -> t_k + h``; returns the new time."""
        t = self.time_s
        if self.kind == "cs":
            try:
                if self._raw is not None:
                    self._raw_status("fmi2DoStep", self._raw[0](self.fmu.component, t, self.h, 1))
                else:
                    self._call("fmi2DoStep", self.fmu.doStep, t, self.h, 1)
            except FmuStepError as exc:
                if exc.status == "discard":
                    self._discarded(t)
                raise
        else:
            self._me_step(t, self.t0 + (self.k + 1) * self.h)
        self.k += 1
        self._inputs_changed = False
        return self.time_s

    def _discarded(self, t: float) -> None:
        from fmpy.fmi2 import fmi2Terminated

        try:
            terminated = bool(self.fmu.getBooleanStatus(fmi2Terminated))
        except Exception:  # fmi2GetBooleanStatus is optional for the FMU
            terminated = False
        if terminated:
            raise FmuTerminated(self.name, "fmi2DoStep", "discard (terminated)", t) from None

    def _me_step(self, t: float, t_end: float) -> None:
        solver = self._solver
        if self._inputs_changed:
            solver.reset(t)
        while t < t_end and not math.isclose(
            t, t_end, rel_tol=0, abs_tol=1e-12 * max(1.0, abs(t_end))
        ):
            t_next = t_end
            te = self._next_event
            if te is not None and te < t_next and not math.isclose(te, t_next, abs_tol=1e-12):
                t_next = te
            time_event = te is not None and math.isclose(t_next, te, abs_tol=1e-12)
            state_event, _, t = self._call("solver", solver.step, t, t_next)
            self._call("fmi2SetTime", self.fmu.setTime, t)
            step_event, terminate = False, False
            if self.model.description.modelExchange.needsCompletedIntegratorStep:
                step_event, terminate = self._call(
                    "fmi2CompletedIntegratorStep", self.fmu.completedIntegratorStep
                )
            if terminate:
                raise FmuTerminated(self.name, "fmi2CompletedIntegratorStep", "terminate", t)
            if state_event or time_event or step_event:
                self._call("fmi2EnterEventMode", self.fmu.enterEventMode)
                self._event_iteration()
                self._call("fmi2EnterContinuousTimeMode", self.fmu.enterContinuousTimeMode)
                solver.reset(t)
        self._call("fmi2SetTime", self.fmu.setTime, t_end)

    def advance(self, n: int) -> float:
        """``n`` communication steps without exchanging values."""
        for _ in range(int(n)):
            self.do_step()
        return self.time_s

    # -- end ---------------------------------------------------------------------------------
    def close(self) -> None:
        """``fmi2Terminate``, ``fmi2FreeInstance``, unload (idempotent; safe after errors)."""
        if self._broken:
            # pythonfmu 0.7 already released its Python objects when the call failed and would
            # release them again in fmi2FreeInstance (a crash): the instance is left as it is
            _LEAKED.append(self.fmu)
            self._live = False
        if self._live and not self._abandoned:
            self._live = False
            try:
                self._call("fmi2Terminate", self.fmu.terminate)
            except FmuStepError as exc:  # an FMU in error state may refuse to terminate
                log.info("%s", exc)
            try:
                self._call("fmi2FreeInstance", self.fmu.freeInstance)
            except FmuStepError as exc:
                log.warning("%s", exc)
        self._solver = None
        if self._worker is not None and not self._abandoned:
            self._worker.stop()
            self._worker = None

    def __enter__(self) -> FmuInstance:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def simulate(
    model: FmuModel,
    stop_time_s: float,
    step_size_s: float,
    outputs: Sequence[str],
    *,
    kind: str | None = None,
    start_values: Mapping[str, float] | None = None,
    inputs: Callable[[float], Mapping[str, float]] | None = None,
    call_logger: Callable[[str], None] | None = None,
) -> np.ndarray:
    """Run one instance from 0 to ``stop_time_s``; returns rows ``[time, *outputs]``.

    ``inputs(t)`` (optional) gives the input values applied before each step.
    """
    n = round(stop_time_s / step_size_s)
    out = np.empty((n + 1, 1 + len(outputs)))
    with FmuInstance(model, kind=kind, step_size_s=step_size_s, call_logger=call_logger) as inst:
        inst.start(start_values, inputs(0.0) if inputs else None, stop_time_s=stop_time_s)
        out[0] = [0.0, *inst.get(outputs)]
        for k in range(n):
            if inputs is not None:
                inst.set(inputs(inst.time_s))
            inst.do_step()
            out[k + 1] = [inst.time_s, *inst.get(outputs)]
    return out
