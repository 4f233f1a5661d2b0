"""Co-simulation master: several FMUs and built-in blocks, a connection list, a fixed step.

The master steps every component once per communication step ``h`` in a Gauss-Seidel order
(the reference's ordering): for each component in turn it sets the inputs from the latest
values of the outputs connected to them, calls ``do_step(t_k, h)`` and reads the outputs, so a
component placed after its source sees the value of this step and one placed before it sees
the value of the previous step (a *delayed* connection). Time is ``t_k = t0 + k*h``.

The order is ``order`` when given (a permutation of the component names), else a topological
order of the connection graph in which a cycle is opened at the first component (in
declaration order) that cannot be placed; :attr:`Master.delayed` names the connections that
then run one step late. A cycle along which every output depends *directly* on the input
before it (FMU ``ModelStructure`` dependencies, block ``feedthrough``) is an algebraic loop:
a delay would change the answer, so it is refused with the loop named, unless one of its
connections is marked ``delay = true``.

Connections check their units: an output in ``rpm`` cannot feed an input in ``rad/s``.
:func:`load_system` reads a system TOML (see README, "Co-simulation").
"""

from __future__ import annotations

import logging
import math
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from plant.errors import ConfigError
from plant.fmu.blocks import Block, make_block
from plant.fmu.description import FmuModel, open_fmu
from plant.fmu.errors import FmuConnectionError
from plant.fmu.instance import FmuInstance

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------ components
class FmuComponent:
    """An FMU as a master component (the API of :class:`plant.fmu.blocks.Block`)."""

    def __init__(
        self,
        model: FmuModel,
        name: str,
        *,
        kind: str | None = None,
        start_values: Mapping[str, float] | None = None,
        call_logger: Callable[[str], None] | None = None,
        time_limit_s: float | None = None,
        owns_model: bool = False,
    ) -> None:
        self.model = model
        self.name = name
        self.kind = kind
        self.start_values = dict(start_values or {})
        for n in self.start_values:
            model.variable(n)
        self.call_logger = call_logger
        self.time_limit_s = time_limit_s
        self.owns_model = owns_model
        self.inst: FmuInstance | None = None
        self.inputs = {v.name: v.unit for v in model.by_causality("input")}
        self.outputs = {v.name: v.unit for v in model.by_causality("output")}
        self.feedthrough = self._dependencies()

    def _dependencies(self) -> dict[str, tuple[str, ...]]:
        inputs = tuple(self.inputs)
        deps: dict[str, tuple[str, ...]] = {o: inputs for o in self.outputs}  # FMI default
        for unk in self.model.description.outputs or ():
            name = unk.variable.name
            if unk.dependencies is not None:
                # every kind of dependency (dependent, constant, fixed, tunable, discrete) is a
                # direct one within a communication point
                deps[name] = tuple(d.name for d in unk.dependencies if d.name in self.inputs)
        return deps

    def unit(self, port: str) -> str:
        return self.model.variable(port).unit

    def start(self, t0: float, h: float, inputs: Mapping[str, float] | None = None) -> None:
        self.inst = FmuInstance(
            self.model,
            name=self.name,
            kind=self.kind,
            step_size_s=h,
            start_time_s=t0,
            call_logger=self.call_logger,
            time_limit_s=self.time_limit_s,
        )
        self.inst.start(self.start_values, inputs)
        # the hot path calls the instance's bound methods directly
        self.set = self.inst.set  # type: ignore[method-assign]
        self.do_step = self.inst.do_step  # type: ignore[method-assign]
        self.get = self.inst.get  # type: ignore[method-assign]

    def set(self, values: Mapping[str, float]) -> None:
        self.inst.set(values)  # type: ignore[union-attr]

    def do_step(self) -> float:
        return self.inst.do_step()  # type: ignore[union-attr]

    def get(self, names: Sequence[str]) -> list[float]:
        return self.inst.get(names)  # type: ignore[union-attr]

    def close(self) -> None:
        if self.inst is not None:
            self.inst.close()
            self.inst = None
        if self.owns_model:
            self.model.close()


class BlockComponent:
    """A built-in :class:`Block` as a master component."""

    def __init__(self, block: Block) -> None:
        self.block = block
        self.name = block.name
        self.inputs = {p.name: p.unit for p in block.inputs}
        self.outputs = {p.name: p.unit for p in block.outputs}
        self.feedthrough = {o: tuple(block.feedthrough.get(o, ())) for o in self.outputs}

    def unit(self, port: str) -> str:
        return self.block.port(port).unit

    def start(self, t0: float, h: float, inputs: Mapping[str, float] | None = None) -> None:
        self.block.start(t0, h, inputs)

    def set(self, values: Mapping[str, float]) -> None:
        self.block.set(values)

    def do_step(self) -> float:
        return self.block.do_step()

    def get(self, names: Sequence[str]) -> list[float]:
        return self.block.get(names)

    def close(self) -> None:
        self.block.close()


Component = FmuComponent | BlockComponent


@dataclass(frozen=True)
class Connection:
    """``src`` output -> ``dst`` input, each ``component.port``; ``delay`` opens a loop."""

    src: str
    dst: str
    delay: bool = False

    @property
    def src_comp(self) -> str:
        return self.src.split(".", 1)[0]

    @property
    def dst_comp(self) -> str:
        return self.dst.split(".", 1)[0]


def _split(ref: str, what: str) -> tuple[str, str]:
    comp, sep, port = ref.partition(".")
    if not comp or not sep or not port:
        raise FmuConnectionError(f"connection {what} {ref!r} must be COMPONENT.PORT", key=ref)
    return comp, port


# ------------------------------------------------------------------------------ ordering
def _check_connections(comps: Mapping[str, Component], conns: Sequence[Connection]) -> None:
    seen: dict[str, str] = {}
    for c in conns:
        sc, sp = _split(c.src, "from")
        dc, dp = _split(c.dst, "to")
        for comp, port, side, table in ((sc, sp, "output", "outputs"), (dc, dp, "input", "inputs")):
            if comp not in comps:
                raise FmuConnectionError(
                    f"connection {c.src} -> {c.dst}: no component {comp!r}; components: "
                    f"{', '.join(comps)}",
                    key=comp,
                )
            ports = getattr(comps[comp], table)
            if port not in ports:
                raise FmuConnectionError(
                    f"connection {c.src} -> {c.dst}: {comp!r} has no {side} {port!r}; "
                    f"{table}: {', '.join(ports) or '(none)'}",
                    key=f"{comp}.{port}",
                )
        if c.dst in seen:
            raise FmuConnectionError(
                f"input {c.dst} is connected twice (from {seen[c.dst]} and {c.src})", key=c.dst
            )
        seen[c.dst] = c.src
        us, ud = comps[sc].unit(sp), comps[dc].unit(dp)
        if us and ud and us != ud:
            raise FmuConnectionError(
                f"connection {c.src} -> {c.dst}: unit {us!r} does not match {ud!r}", key=c.dst
            )


def algebraic_loop(comps: Mapping[str, Component], conns: Sequence[Connection]) -> list[str] | None:
    """A cycle of ports with only direct dependencies (outputs to inputs), or None."""
    graph: dict[str, list[str]] = {}
    for c in conns:
        if not c.delay:
            graph.setdefault(c.src, []).append(c.dst)
    for name, comp in comps.items():
        for out, ins in comp.feedthrough.items():
            for i in ins:
                graph.setdefault(f"{name}.{i}", []).append(f"{name}.{out}")
    color: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        color[node] = 1
        stack.append(node)
        for nxt in graph.get(node, ()):
            if color.get(nxt) == 1:
                return [*stack[stack.index(nxt) :], nxt]
            if nxt not in color:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        color[node] = 2
        return None

    for node in list(graph):
        if node not in color:
            found = visit(node)
            if found:
                return found
    return None


def gauss_seidel_order(
    names: Sequence[str], conns: Sequence[Connection], order: Sequence[str] | None = None
) -> list[str]:
    """The stepping order (see the module docstring)."""
    if order is not None:
        if sorted(order) != sorted(names) or len(set(order)) != len(order):
            raise FmuConnectionError(
                f"order {list(order)} must name every component once: {', '.join(names)}",
                key="order",
            )
        return list(order)
    preds: dict[str, set[str]] = {n: set() for n in names}
    for c in conns:
        if c.src_comp != c.dst_comp:
            preds[c.dst_comp].add(c.src_comp)
    placed: list[str] = []
    left = list(names)
    while left:
        ready = [n for n in left if preds[n] <= set(placed)]
        pick = ready[0] if ready else left[0]  # a cycle: open it at the first declared
        placed.append(pick)
        left.remove(pick)
    return placed


# ------------------------------------------------------------------------------ the master
class Master:
    """Fixed-step Gauss-Seidel co-simulation of components connected by a connection list.

    Parameters
    ----------
    components : mapping of str to component
        :class:`FmuComponent`, :class:`BlockComponent` (or a :class:`Block`, wrapped).
    connections : sequence of Connection
    step_s : float
        Communication step ``h``.
    order : sequence of str, optional
        Explicit stepping order.
    inputs : sequence of str, optional
        ``component.port`` inputs set from outside (:meth:`set`), not by a connection.
    """

    def __init__(
        self,
        components: Mapping[str, Component | Block],
        connections: Sequence[Connection],
        step_s: float,
        *,
        order: Sequence[str] | None = None,
        start_time_s: float = 0.0,
    ) -> None:
        if not (math.isfinite(step_s) and step_s > 0):
            raise ConfigError(f"step_s {step_s} must be positive", key="step_s")
        self.components: dict[str, Component] = {
            n: BlockComponent(c) if isinstance(c, Block) else c for n, c in components.items()
        }
        for n, c in self.components.items():
            if "." in n or not n:
                raise FmuConnectionError(
                    f"component name {n!r} must be non-empty, without '.'", key=n
                )
            c.name = n
        self.connections = list(connections)
        _check_connections(self.components, self.connections)
        loop = algebraic_loop(self.components, self.connections)
        if loop:
            raise FmuConnectionError(
                "algebraic loop: " + " -> ".join(loop) + " (every output on it depends "
                "directly on the input before it; put a component with state into the loop or "
                "mark one of its connections delay = true)",
                key=loop[0],
            )
        self.order = gauss_seidel_order(list(self.components), self.connections, order)
        pos = {n: i for i, n in enumerate(self.order)}
        self.delayed = [
            c for c in self.connections if pos[c.src_comp] >= pos[c.dst_comp] or c.delay
        ]
        self.h = float(step_s)
        self.t0 = float(start_time_s)
        self.k = 0
        self._started = False
        self._plan()

    def _plan(self) -> None:
        keys: list[str] = []
        index: dict[str, int] = {}
        for n in self.order:
            for o in self.components[n].outputs:
                index[f"{n}.{o}"] = len(keys)
                keys.append(f"{n}.{o}")
        self.keys = keys
        self.index = index
        self.values = [0.0] * len(keys)
        self.external: dict[str, dict[str, float]] = {n: {} for n in self.order}
        self._steps: list[tuple[Component, list[tuple[str, int]], list[str], list[int]]] = []
        for n in self.order:
            comp = self.components[n]
            ins = [
                (c.dst.split(".", 1)[1], index[c.src]) for c in self.connections if c.dst_comp == n
            ]
            outs = list(comp.outputs)
            self._steps.append((comp, ins, outs, [index[f"{n}.{o}"] for o in outs]))

    @property
    def time_s(self) -> float:
        return self.t0 + self.k * self.h

    def set(self, ref: str, value: float) -> None:
        """Set an unconnected input ``component.port`` (held until set again)."""
        comp, port = _split(ref, "input")
        if comp not in self.components or port not in self.components[comp].inputs:
            raise FmuConnectionError(f"no input {ref!r}", key=ref)
        if any(c.dst == ref for c in self.connections):
            raise FmuConnectionError(f"input {ref} is driven by a connection", key=ref)
        self.external[comp][port] = float(value)

    def start(self) -> Master:
        """Instantiate and initialise every component in the stepping order."""
        vals = self.values
        try:
            for comp, ins, outs, idx in self._steps:
                u = {p: vals[i] for p, i in ins}
                u.update(self.external[comp.name])
                comp.start(self.t0, self.h, u)
                for i, v in zip(idx, comp.get(outs), strict=True):
                    vals[i] = v
        except BaseException:
            self.close()
            raise
        self._started = True
        self.k = 0
        return self

    def step(self) -> float:
        """One communication step of every component (Gauss-Seidel)."""
        vals = self.values
        external = self.external
        for comp, ins, outs, idx in self._steps:
            if ins or external[comp.name]:
                u = {p: vals[i] for p, i in ins}
                u.update(external[comp.name])
                comp.set(u)
            comp.do_step()
            for i, v in zip(idx, comp.get(outs), strict=True):
                vals[i] = v
        self.k += 1
        return self.time_s

    def get(self, ref: str) -> float:
        try:
            return self.values[self.index[ref]]
        except KeyError:
            raise FmuConnectionError(f"no output {ref!r}", key=ref) from None

    def run(
        self,
        stop_s: float,
        record: Iterable[str] | None = None,
        every: int = 1,
        on_step: Callable[[Master], None] | None = None,
    ) -> dict[str, np.ndarray]:
        """Step until ``stop_s``; returns ``time_s`` and the recorded outputs (every ``every``)."""
        names = list(record) if record is not None else list(self.keys)
        idx = [self.index[n] if n in self.index else self._bad(n) for n in names]
        if not self._started:
            self.start()
        n = round((stop_s - self.time_s) / self.h)
        rows = [[self.time_s, *(self.values[i] for i in idx)]]
        for _ in range(max(n, 0)):
            if on_step is not None:
                on_step(self)
            self.step()
            if self.k % every == 0:
                rows.append([self.time_s, *(self.values[i] for i in idx)])
        arr = np.array(rows)
        return {"time_s": arr[:, 0], **{nm: arr[:, 1 + j] for j, nm in enumerate(names)}}

    def _bad(self, name: str) -> int:
        raise FmuConnectionError(
            f"cannot record {name!r}: not an output; outputs: {', '.join(self.keys)}", key=name
        )

    def close(self) -> None:
        """Terminate and free every component (reverse order; idempotent)."""
        for n in reversed(self.order):
            try:
                self.components[n].close()
            except Exception as exc:  # close the others anyway
                log.warning("closing %s: %s", n, exc)
        self._started = False

    def __enter__(self) -> Master:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------------------ TOML
@dataclass
class System:
    """A loaded system file: the master plus what to record and how long to run."""

    master: Master
    stop_s: float | None
    record: list[str] = field(default_factory=list)


_SYSTEM_KEYS = {"step_s", "stop_s", "start_s", "order", "record"}
_COMP_KEYS = {"fmu", "block", "kind", "parameters", "start", "time_limit_s"}


def _problem(problems: list[str], msg: str) -> None:
    problems.append(msg)


def _components(
    doc: Mapping[str, Any],
    base: Path,
    problems: list[str],
    call_logger: Callable[[str, str], None] | None,
) -> dict[str, Component]:
    comps: dict[str, Component] = {}
    table = doc.get("components")
    if not isinstance(table, dict) or not table:
        problems.append("[components]: at least one component table is needed")
        return comps
    for name, spec in table.items():
        where = f"[components.{name}]"
        if not isinstance(spec, dict):
            problems.append(f"{where}: must be a table")
            continue
        for k in sorted(set(spec) - _COMP_KEYS):
            problems.append(f"{where}: unknown key {k!r}; valid: {', '.join(sorted(_COMP_KEYS))}")
        if ("fmu" in spec) == ("block" in spec):
            problems.append(f'{where}: give exactly one of fmu = "FILE.fmu" or block = "KIND"')
            continue
        try:
            if "fmu" in spec:
                path = Path(spec["fmu"])
                model = open_fmu(path if path.is_absolute() else base / path)
                logger = (lambda msg, _n=name: call_logger(_n, msg)) if call_logger else None
                comps[name] = FmuComponent(
                    model,
                    name,
                    kind=spec.get("kind"),
                    start_values=spec.get("start", {}),
                    call_logger=logger,
                    time_limit_s=spec.get("time_limit_s"),
                    owns_model=True,
                )
            else:
                comps[name] = BlockComponent(
                    make_block(spec["block"], name, **spec.get("parameters", {}))
                )
        except (ConfigError, ValueError) as exc:
            problems.append(f"{where}: {exc}")
    return comps


def load_system(
    path: str | Path, *, call_logger: Callable[[str, str], None] | None = None
) -> System:
    """Read a system TOML: ``[system]`` (step_s, stop_s, order, record), ``[components.NAME]``
    (``fmu = "x.fmu"`` with ``[start]`` values, or ``block = "KIND"`` with ``[parameters]``),
    ``[[connections]]`` (``from``, ``to``, optional ``delay``). FMU paths are relative to the file.
    ``call_logger(component, message)`` receives every FMI call of the FMUs."""
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such system file", key=str(p)) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}", key=str(p)) from None
    problems: list[str] = []
    for k in sorted(set(doc) - {"system", "components", "connections"}):
        problems.append(f"unknown section [{k}]; valid: system, components, connections")
    sysd = doc.get("system", {})
    for k in sorted(set(sysd) - _SYSTEM_KEYS):
        problems.append(f"[system]: unknown key {k!r}; valid: {', '.join(sorted(_SYSTEM_KEYS))}")
    step = sysd.get("step_s")
    if not isinstance(step, int | float) or not step > 0:
        problems.append(f"[system] step_s: a positive number is needed, got {step!r}")
    conns = []
    for i, c in enumerate(doc.get("connections", [])):
        extra = sorted(set(c) - {"from", "to", "delay"})
        if extra or "from" not in c or "to" not in c:
            problems.append(
                f"[[connections]] #{i + 1}: needs from and to (and optional delay); got {sorted(c)}"
            )
            continue
        conns.append(Connection(str(c["from"]), str(c["to"]), bool(c.get("delay", False))))
    comps = _components(doc, p.parent, problems, call_logger)
    try:
        if problems:
            raise ConfigError(
                f"{p}: {problems[0]}"
                + (f" (+{len(problems) - 1} more)" if len(problems) > 1 else ""),
                problems=problems,
            )
        master = Master(
            comps,
            conns,
            float(step),
            order=sysd.get("order"),
            start_time_s=float(sysd.get("start_s", 0.0)),
        )
    except BaseException:
        for c in comps.values():
            c.close()
        raise
    return System(master, sysd.get("stop_s"), list(sysd.get("record", [])))
