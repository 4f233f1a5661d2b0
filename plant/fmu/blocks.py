"""Built-in blocks of the co-simulation master: Python components with the FMU's API.

A :class:`Block` has named input and output ports (with units), parameters, and the
co-simulation step of an FMU: :meth:`Block.set` inputs, :meth:`Block.do_step` from ``t`` to
``t + h``, :meth:`Block.get` outputs. ``feedthrough`` lists, per output, the inputs it depends
on *directly* (within the same communication point); the master uses it to find algebraic
loops. Blocks are registered by name (:data:`BLOCKS`) so a connection list (TOML) can name
them, and :mod:`plant.fmu.export` can wrap any block as an FMU.

The generic blocks here (``constant``, ``gain``, ``lag``, ``step``) are for building and
testing systems; the seed speed loop's blocks are in :mod:`plant.fmu.seed`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

from plant.errors import ConfigError, SignalError, UnknownNameError


@dataclass(frozen=True)
class Port:
    """An input or output of a block: name, unit, start value, description."""

    name: str
    unit: str = ""
    start: float = 0.0
    description: str = ""


class Block:
    """Base class of the built-in blocks (see the module docstring).

    Subclasses set :attr:`kind`, :attr:`inputs`, :attr:`outputs`, :attr:`parameters`
    (defaults; a value given to ``__init__`` must be one of them), optionally
    :attr:`feedthrough`, and implement :meth:`reset` and :meth:`step`.
    """

    kind: ClassVar[str] = ""
    description: ClassVar[str] = ""
    inputs: ClassVar[tuple[Port, ...]] = ()
    outputs: ClassVar[tuple[Port, ...]] = ()
    parameters: ClassVar[dict[str, float]] = {}
    feedthrough: ClassVar[dict[str, tuple[str, ...]]] = {}

    def __init__(self, name: str | None = None, **params: float) -> None:
        self.name = name or self.kind
        unknown = sorted(set(params) - set(self.parameters))
        if unknown:
            raise ConfigError(
                f"block {self.name!r} ({self.kind}): unknown parameter {unknown[0]!r}; valid: "
                f"{', '.join(sorted(self.parameters)) or '(none)'}",
                key=unknown[0],
            )
        self.p: dict[str, float] = dict(self.parameters)
        for k, v in params.items():
            try:
                f = float(v)
            except (TypeError, ValueError):
                raise ConfigError(
                    f"block {self.name!r}: parameter {k} = {v!r} is not a number", key=k
                ) from None
            if not math.isfinite(f):
                raise ConfigError(f"block {self.name!r}: parameter {k} = {v} is not finite", key=k)
            self.p[k] = f
        self.check()
        self.u: dict[str, float] = {p.name: p.start for p in self.inputs}
        self.y: dict[str, float] = {p.name: p.start for p in self.outputs}
        self.t0 = 0.0
        self.h = 0.0
        self.k = 0

    # -- what subclasses implement ----------------------------------------------------------
    def check(self) -> None:
        """Validate :attr:`p` (raise :class:`ConfigError`)."""

    def reset(self) -> None:
        """Initial state from :attr:`p` and :attr:`u`; set :attr:`y` to the initial outputs."""

    def step(self, t: float, h: float) -> None:
        """Advance from ``t`` to ``t + h`` with the inputs :attr:`u`; update :attr:`y`."""
        raise NotImplementedError

    # -- the FMU-like API --------------------------------------------------------------------
    def start(self, t0: float, h: float, inputs: Mapping[str, float] | None = None) -> Block:
        """Initialise at ``t0`` for communication step ``h``."""
        self.t0, self.h, self.k = float(t0), float(h), 0
        if inputs:
            self.set(inputs)
        self.reset()
        return self

    def set(self, values: Mapping[str, float]) -> None:
        u = self.u
        for n, v in values.items():
            if n not in u:
                raise SignalError(
                    f"block {self.name!r} has no input {n!r}; inputs: {', '.join(u) or '(none)'}",
                    signal=n,
                    valid=u,
                )
            u[n] = float(v)

    def get(self, names: Sequence[str]) -> list[float]:
        y = self.y
        try:
            return [y[n] for n in names]
        except KeyError as exc:
            raise SignalError(
                f"block {self.name!r} has no output {exc.args[0]!r}; outputs: {', '.join(y)}",
                signal=exc.args[0],
                valid=y,
            ) from None

    @property
    def time_s(self) -> float:
        return self.t0 + self.k * self.h

    def do_step(self) -> float:
        self.step(self.time_s, self.h)
        self.k += 1
        return self.time_s

    def close(self) -> None:
        """Nothing to free (API symmetry with :class:`plant.fmu.instance.FmuInstance`)."""

    def port(self, name: str) -> Port:
        for p in (*self.inputs, *self.outputs):
            if p.name == name:
                return p
        raise SignalError(f"block {self.name!r} ({self.kind}) has no port {name!r}", signal=name)


BLOCKS: dict[str, type[Block]] = {}


def register(cls: type[Block]) -> type[Block]:
    """Class decorator: add a block class to :data:`BLOCKS` under ``cls.kind``."""
    if not cls.kind or cls.kind in BLOCKS:
        raise ValueError(f"block kind {cls.kind!r} empty or registered twice")
    BLOCKS[cls.kind] = cls
    return cls


def make_block(kind: str, name: str | None = None, **params: Any) -> Block:
    """A block by its registered kind."""
    import plant.fmu.seed  # noqa: F401  (registers the seed loop's blocks)

    try:
        cls = BLOCKS[kind]
    except KeyError:
        raise UnknownNameError("block", kind, BLOCKS) from None
    return cls(name, **params)


# ------------------------------------------------------------------------------ generic
@register
class Constant(Block):
    kind = "constant"
    description = "y = value"
    outputs = (Port("y"),)
    parameters: ClassVar[dict[str, float]] = {"value": 0.0}

    def reset(self) -> None:
        self.y["y"] = self.p["value"]

    def step(self, t: float, h: float) -> None:
        self.y["y"] = self.p["value"]


@register
class Gain(Block):
    kind = "gain"
    description = "y = k*u (direct feedthrough)"
    inputs = (Port("u"),)
    outputs = (Port("y"),)
    parameters: ClassVar[dict[str, float]] = {"k": 1.0}
    feedthrough: ClassVar[dict[str, tuple[str, ...]]] = {"y": ("u",)}

    def reset(self) -> None:
        self.y["y"] = self.p["k"] * self.u["u"]

    def step(self, t: float, h: float) -> None:
        self.y["y"] = self.p["k"] * self.u["u"]


@register
class Lag(Block):
    kind = "lag"
    description = "first-order lag tau*dy/dt = k*u - y, exact for an input held over the step"
    inputs = (Port("u"),)
    outputs = (Port("y"),)
    parameters: ClassVar[dict[str, float]] = {"tau_s": 1.0, "k": 1.0, "y0": 0.0}

    def check(self) -> None:
        if not self.p["tau_s"] > 0:
            raise ConfigError(f"block {self.name!r}: tau_s must be positive", key="tau_s")

    def reset(self) -> None:
        self.y["y"] = self.p["y0"]

    def step(self, t: float, h: float) -> None:
        a = math.exp(-h / self.p["tau_s"])
        self.y["y"] = a * self.y["y"] + (1.0 - a) * self.p["k"] * self.u["u"]


@register
class Step(Block):
    kind = "step"
    description = "y = before until t_s, then after (the value at the end of the step)"
    outputs = (Port("y"),)
    parameters: ClassVar[dict[str, float]] = {"t_s": 1.0, "before": 0.0, "after": 1.0}

    def reset(self) -> None:
        self.y["y"] = self.p["before"] if self.t0 < self.p["t_s"] else self.p["after"]

    def step(self, t: float, h: float) -> None:
        self.y["y"] = self.p["before"] if t + h < self.p["t_s"] - 1e-12 else self.p["after"]
