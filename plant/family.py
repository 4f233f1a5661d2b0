"""The plant family: one FMI-shaped interface, many plants, a lazy registry.

A plant is a co-simulation slave in the sense of FMI 2.0 (the FMPy slave is the model): it
declares its variables (:class:`PlantSignal`: name, unit, range, causality), its model and
control rates, and offers ``reset`` / ``step`` / ``get`` / ``set`` by name, plus the safe
state the server's watchdog needs. It does no I/O: a separate runner paces it and a separate
server publishes it.

======================  ===============================================================
FMI 2.0 (FMPy slave)     :class:`PlantModel`
======================  ===============================================================
modelDescription         :meth:`PlantModel.signals` (+ :meth:`describe`)
instantiate / setup      the registry's factory: ``get_plant(name, **options)``
enterInitialization..    :meth:`PlantModel.reset` (``**params``: the parameters)
doStep(t, h)             :meth:`PlantModel.step` (``h`` = ``dt_s``), :meth:`step_to`
getReal / setReal        :meth:`PlantModel.get` / :meth:`PlantModel.set` (by name)
terminate                :meth:`PlantModel.close`
======================  ===============================================================

Registry
--------
``register_plant(name, "module:factory")`` records where a plant lives without importing it;
``get_plant(name, **options)`` imports that one module and calls ``factory(name, **options)``;
``list_plants()`` lists the names. Adding a plant never imports the others.

Adding a plant: implement :class:`PlantModel` in its own module (``plant/<family>/...``) with
a factory ``make(name: str, **options) -> PlantModel``, and add one ``register_plant`` line to
:data:`_BUILTIN` below (or call :func:`register_plant` from your own code); run
``tests/plant/test_family.py`` (the contract test runs against every registered plant).
"""

from __future__ import annotations

import abc
import importlib
import math
import re
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from plant.errors import ConfigError, PlantError, SignalError, UnknownNameError

__all__ = [
    "CAUSALITIES",
    "PlantEntry",
    "PlantModel",
    "PlantSignal",
    "SetReport",
    "get_plant",
    "list_plants",
    "plant_entry",
    "register_plant",
]

Causality = Literal["input", "output", "parameter"]
CAUSALITIES: tuple[str, ...] = ("input", "output", "parameter")

#: The project's signal-name style: lower-case words joined by ``_``, the unit last
#: (``speed_rpm``, ``t_exh_c``); dimensionless signals may omit the unit (``lambda``, ``gear``).
NAME_RE = re.compile(r"^[a-z][a-z0-9]*(_[a-z0-9]+)*$")


@dataclass(frozen=True, slots=True)
class PlantSignal:
    """One variable of a plant (an FMI ScalarVariable).

    Attributes
    ----------
    name : str
        ``snake_case_unit`` name (``speed_rpm``, ``fuel_demand_pct``).
    unit : str
        Physical unit as shown to users (``"rpm"``, ``"%"``, ``"-"`` for dimensionless).
    min, max : float
        Physical range. Inputs outside it are clamped and reported by :meth:`PlantModel.set`.
    causality : {"input", "output", "parameter"}
        ``input``: set while stepping; ``output``: computed; ``parameter``: set by
        :meth:`PlantModel.reset` only.
    description : str
        One line for listings, DBC comments and plot axes.
    start : float, optional
        Value after :meth:`PlantModel.reset` where it is fixed (FMI ``start``).
    values : tuple of str
        For an enumeration (FMI Enumeration): the item names; the value is the item's index
        (``set`` also accepts the item name).
    resolution : float
        Quantisation step on the wire (CAN); default 1/100 of a unit.
    """

    name: str
    unit: str
    min: float
    max: float
    causality: Causality
    description: str = ""
    start: float | None = None
    values: tuple[str, ...] = ()
    resolution: float = 0.01

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not NAME_RE.match(self.name):
            raise ConfigError(
                f"plant signal name {self.name!r} is not snake_case_unit "
                "(lower-case words joined by '_', e.g. speed_rpm)",
                key="name",
            )
        if self.causality not in CAUSALITIES:
            raise UnknownNameError("signal causality", str(self.causality), CAUSALITIES)
        lo, hi = float(self.min), float(self.max)
        if math.isnan(lo) or math.isnan(hi) or lo > hi:
            raise ConfigError(
                f"plant signal {self.name!r}: range [{self.min}, {self.max}] is not min <= max",
                key=self.name,
            )
        if self.values and (lo != 0.0 or hi != len(self.values) - 1):
            raise ConfigError(
                f"plant signal {self.name!r}: an enumeration of {len(self.values)} items "
                f"must have the range [0, {len(self.values) - 1}]",
                key=self.name,
            )
        if not self.resolution > 0:
            raise ConfigError(
                f"plant signal {self.name!r}: resolution must be positive", key=self.name
            )

    def clamp(self, value: float) -> float:
        """``value`` limited to ``[min, max]``."""
        return min(max(value, self.min), self.max)

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (for ``--json`` listings)."""
        out: dict[str, Any] = {
            "name": self.name,
            "unit": self.unit,
            "min": self.min,
            "max": self.max,
            "causality": self.causality,
            "description": self.description,
        }
        if self.start is not None:
            out["start"] = self.start
        if self.values:
            out["values"] = list(self.values)
        return out


@dataclass(slots=True)
class SetReport:
    """What :meth:`PlantModel.set` did: the names clamped to their range, and those not
    applied (e.g. demands while the safe state is latched)."""

    clamped: list[str] = field(default_factory=list)
    ignored: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, list[str]]:
        """``{"clamped": [...]}`` plus ``"ignored"`` when any (the server's reply body)."""
        out = {"clamped": sorted(set(self.clamped))}
        if self.ignored:
            out["ignored"] = list(self.ignored)
        return out


class PlantModel(abc.ABC):
    """The interface every plant of the family implements (FMI 2.0 co-simulation shaped).

    Lifecycle: the factory builds it (ready, as after :meth:`reset` with default
    parameters); then any number of ``set`` / ``step`` / ``get``; :meth:`reset` starts over;
    :meth:`close` releases resources. Not thread-safe: one owner steps it.

    Subclasses implement the abstract members; :meth:`step_to`, :meth:`inputs`,
    :meth:`outputs`, :meth:`parameters`, :meth:`signal`, :meth:`describe` and
    :meth:`validate_inputs` are provided. :meth:`steady_state`, :meth:`snapshot` /
    :meth:`restore` are optional (they raise :class:`NotImplementedError` by default).
    """

    #: Registry name (``"pc-2.0"``); set by the factory.
    name: str = ""
    #: One line for ``python -m plant list``.
    description: str = ""

    # -- model description --------------------------------------------------------------
    @abc.abstractmethod
    def signals(self) -> tuple[PlantSignal, ...]:
        """Every variable: inputs, outputs and parameters (names unique)."""

    @property
    @abc.abstractmethod
    def model_rate_hz(self) -> float:
        """Rate of the model's fixed base step (the smallest step :meth:`step` takes)."""

    @property
    @abc.abstractmethod
    def control_rate_hz(self) -> float:
        """Rate of the control unit's task (an integer divisor of :attr:`model_rate_hz`)."""

    # -- lifecycle ------------------------------------------------------------------------
    @abc.abstractmethod
    def reset(self, **params: float) -> None:
        """Back to the initial state at time 0, with the given parameters (names of
        ``causality="parameter"`` signals; those not given keep their value).

        Raises
        ------
        SignalError
            Unknown parameter or non-finite value.
        """

    @abc.abstractmethod
    def step(self, dt_s: float) -> None:
        """Advance the simulation by ``dt_s`` (a whole number of base steps).

        Raises
        ------
        ConfigError
            ``dt_s`` negative or not a multiple of ``1 / model_rate_hz``.
        PlantError
            The simulation diverged.
        """

    @abc.abstractmethod
    def get(self, names: Iterable[str] | None = None) -> dict[str, float]:
        """Current values by name (all outputs when ``names`` is None).

        Raises
        ------
        SignalError
            An unknown name (the message lists the valid ones).
        """

    @abc.abstractmethod
    def set(self, values: Mapping[str, float | str]) -> SetReport:
        """Set inputs by name; out-of-range values are clamped and reported.

        Nothing is applied if any name is unknown, not an input, or its value not finite.

        Raises
        ------
        SignalError
            Unknown / non-input name or non-finite value.
        """

    @property
    @abc.abstractmethod
    def time_s(self) -> float:
        """Simulated time since the reset, s."""

    # -- safe state (the server's watchdog) -----------------------------------------------
    @abc.abstractmethod
    def safe_state(self) -> None:
        """Latch the plant's safe state (e.g. fuel off); demands are ignored until
        :meth:`clear_safe_state`. Idempotent."""

    @abc.abstractmethod
    def clear_safe_state(self) -> None:
        """Unlatch the safe state; the plant resumes from zero demand."""

    @property
    @abc.abstractmethod
    def safe(self) -> bool:
        """True while the safe state is latched."""

    # -- optional ---------------------------------------------------------------------------
    def steady_state(self, inputs: Mapping[str, float]) -> dict[str, float]:
        """Noise-free equilibrium for the given inputs (where meaningful).

        Raises
        ------
        NotImplementedError
            The plant has no steady state.
        """
        raise NotImplementedError(f"plant {self.name!r} has no steady state")

    def snapshot(self) -> Any:
        """Opaque copy of the full state, for :meth:`restore`."""
        raise NotImplementedError(f"plant {self.name!r} cannot take snapshots")

    def restore(self, state: Any) -> None:
        """Restore a :meth:`snapshot`."""
        raise NotImplementedError(f"plant {self.name!r} cannot restore snapshots")

    def close(self) -> None:  # noqa: B027 - optional hook, nothing to release by default
        """Release resources (FMI terminate); the default does nothing."""

    # -- provided ---------------------------------------------------------------------------
    def step_to(self, time_s: float) -> None:
        """Advance to simulated time ``time_s`` (rounded to the base step)."""
        n = round((float(time_s) - self.time_s) * self.model_rate_hz)
        if n < 0:
            raise ConfigError(
                f"step_to({time_s}): the plant is already at t={self.time_s:.6f} s", key="time_s"
            )
        self.step(n / self.model_rate_hz)

    def base_steps(self, dt_s: float) -> int:
        """``dt_s`` as a whole number of base steps (for :meth:`step` implementations)."""
        try:
            dt = float(dt_s)
        except (TypeError, ValueError):
            raise ConfigError(f"step: dt_s {dt_s!r} is not a number", key="dt_s") from None
        n = round(dt * self.model_rate_hz)
        if not math.isfinite(dt) or dt < 0 or abs(n - dt * self.model_rate_hz) > 1e-6:
            raise ConfigError(
                f"step: dt_s={dt_s} must be a non-negative multiple of the base step "
                f"{1.0 / self.model_rate_hz:g} s",
                key="dt_s",
            )
        return int(n)

    def _by_name(self) -> dict[str, PlantSignal]:
        table = getattr(self, "_family_signal_table", None)
        if table is None:
            table = {}
            for s in self.signals():
                if s.name in table:
                    raise PlantError(f"plant {self.name!r} declares the signal {s.name!r} twice")
                table[s.name] = s
            self._family_signal_table = table
        return table

    def signal(self, name: str) -> PlantSignal:
        """The :class:`PlantSignal` called ``name`` (SignalError listing the valid ones)."""
        table = self._by_name()
        try:
            return table[name]
        except KeyError:
            raise SignalError(
                f"plant {self.name!r} has no signal {name!r}; valid: {', '.join(sorted(table))}",
                signal=name,
                valid=table,
            ) from None

    def inputs(self) -> tuple[PlantSignal, ...]:
        """The ``input`` signals."""
        return tuple(s for s in self.signals() if s.causality == "input")

    def outputs(self) -> tuple[PlantSignal, ...]:
        """The ``output`` signals."""
        return tuple(s for s in self.signals() if s.causality == "output")

    def parameters(self) -> tuple[PlantSignal, ...]:
        """The ``parameter`` signals."""
        return tuple(s for s in self.signals() if s.causality == "parameter")

    def validate_inputs(
        self, values: Mapping[str, float | str], causality: Causality = "input"
    ) -> tuple[dict[str, float], list[str]]:
        """Check names and values of a :meth:`set` (or :meth:`reset`) call, clamp to range.

        Returns
        -------
        (dict, list)
            Name -> clamped value, and the names that were clamped.

        Raises
        ------
        SignalError
            Unknown name, wrong causality, non-number, non-finite value, unknown enum item.
        """
        if not isinstance(values, Mapping):
            raise SignalError(f"{causality}s must be a mapping name -> value")
        out: dict[str, float] = {}
        clamped: list[str] = []
        for name, value in values.items():
            sig = self.signal(name)
            if sig.causality != causality:
                valid = [s.name for s in self.signals() if s.causality == causality]
                raise SignalError(
                    f"plant {self.name!r}: {name!r} is {_a(sig.causality)}, not "
                    f"{_a(causality)}; {causality}s: {', '.join(valid)}",
                    signal=name,
                    valid=valid,
                )
            out[name] = _value(sig, value)
            v = sig.clamp(out[name])
            if v != out[name]:
                clamped.append(name)
                out[name] = v
        return out, clamped

    def describe(self) -> dict[str, Any]:
        """The model description as a plain dict (name, rates, signals)."""
        return {
            "name": self.name,
            "description": self.description,
            "model_rate_hz": self.model_rate_hz,
            "control_rate_hz": self.control_rate_hz,
            "signals": [s.as_dict() for s in self.signals()],
        }


def _a(word: str) -> str:
    return ("an " if word[0] in "aeiou" else "a ") + word


def _value(sig: PlantSignal, value: float | str) -> float:
    if isinstance(value, str) and sig.values:
        if value not in sig.values:
            raise UnknownNameError(sig.name, value, sig.values)
        return float(sig.values.index(value))
    if isinstance(value, bool):
        return float(value)
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise SignalError(
            f"signal {sig.name!r}: value {value!r} is not a number", signal=sig.name
        ) from None
    if not math.isfinite(f):
        raise SignalError(f"signal {sig.name!r}: value {f} is not finite", signal=sig.name)
    if sig.values and f != round(f):
        raise SignalError(
            f"signal {sig.name!r}: {f} is not an item index of {', '.join(sig.values)}",
            signal=sig.name,
        )
    return f


# ==================================================================================================
# Registry
# ==================================================================================================
@dataclass(frozen=True, slots=True)
class PlantEntry:
    """Where a plant lives: ``target`` is ``"module:factory"``, imported on first use."""

    name: str
    target: str
    family: str = ""
    description: str = ""


_LOCK = threading.Lock()

#: The shipped plants: (name, "module:factory", family, description). One line per plant.
_BUILTIN: tuple[tuple[str, str, str, str], ...] = (
    ("pc-2.0", "plant.diesel:make", "car-diesel", "2.0 l passenger-car diesel, driveline, ECU"),
    (
        "hd-12.7",
        "plant.diesel:make",
        "car-diesel",
        "12.7 l heavy-duty diesel (Wahlstrom & Eriksson)",
    ),
    (
        "aero-diesel",
        "plant.models.aero.plant:make",
        "aero-diesel",
        "aviation diesel, 6-cyl boxer 172 kW, governed propeller, test ECU",
    ),
    (
        "turbojet",
        "plant.turbojet.family_plant:make",
        "gas-turbine",
        "single-spool turbojet + FCU + min-max ECU (Montazeri-Gh 2012)",
    ),
    (
        "gt-2shaft",
        "plant.gasturbine.family_plant:make",
        "gas-turbine",
        "two-shaft industrial gas turbine, VIGV, min-max control (Montazeri-Gh 2018)",
    ),
)

#: Name -> entry; the shipped plants first (strings only: nothing is imported).
_REGISTRY: dict[str, PlantEntry] = {n: PlantEntry(n, t, f, d) for n, t, f, d in _BUILTIN}


def register_plant(
    name: str, target: str, *, family: str = "", description: str = "", replace: bool = False
) -> PlantEntry:
    """Record a plant under ``name``; ``target`` (``"package.module:factory"``) is imported
    only by :func:`get_plant`.

    Raises
    ------
    ConfigError
        Bad name or target, or ``name`` already registered to another target (unless
        ``replace``).
    """
    if not isinstance(name, str) or not re.match(r"^[a-z0-9][a-z0-9.\-_]*$", name):
        raise ConfigError(
            f"plant name {name!r}: lower-case letters, digits, '.', '-', '_'", key="name"
        )
    module, sep, attr = str(target).partition(":")
    if not module or not sep or not attr:
        raise ConfigError(f"plant {name!r}: target {target!r} must be 'module:factory'", key=name)
    entry = PlantEntry(name, target, family, description)
    with _LOCK:
        old = _REGISTRY.get(name)
        if old is not None and old.target != target and not replace:
            raise ConfigError(f"plant {name!r} is already registered to {old.target}", key=name)
        _REGISTRY[name] = entry
    return entry


def list_plants() -> tuple[str, ...]:
    """Names of every registered plant, in registration order."""
    return tuple(_REGISTRY)


def plant_entry(name: str) -> PlantEntry:
    """The registry entry of ``name`` (UnknownNameError naming the family)."""
    entry = _REGISTRY.get(name)
    if entry is None:
        raise UnknownNameError("plant model", str(name), list_plants())
    return entry


def get_plant(name: str, **options: Any) -> PlantModel:
    """Build the plant ``name``: import its module, call ``factory(name, **options)``.

    Raises
    ------
    UnknownNameError
        ``name`` is not registered (the message lists the family).
    PlantError
        The plant's module or factory cannot be loaded.
    """
    entry = plant_entry(name)
    module_name, _, attr = entry.target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise PlantError(f"plant {name!r}: cannot import {module_name} ({exc})") from exc
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise PlantError(f"plant {name!r}: {entry.target} is not a callable factory")
    plant = factory(name, **options)
    if not isinstance(plant, PlantModel):
        raise PlantError(
            f"plant {name!r}: {entry.target} returned a {type(plant).__name__}, not a PlantModel"
        )
    return plant
