"""pythonfmu slaves: a built-in block, or the diesel plant, as an FMI 2.0 co-simulation FMU.

:mod:`plant.fmu.export` writes a two-line script that subclasses one of these with a
``CONFIG`` dict and builds it with pythonfmu; the FMU carries this ``plant`` package in its
resources. pythonfmu does not write units or output dependencies, so :meth:`_UnitsXml.to_xml`
adds ``UnitDefinitions``, the ``unit`` of every Real and the ``ModelStructure`` dependencies
(an output that does not feed through gets ``dependencies=""``, so a master does not see an
algebraic loop that is not there).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.variables import Boolean, Integer, Real


def hold_module_dict(namespace: dict[str, Any]) -> None:
    """Work around pythonfmu 0.7's ``findClass``: for every instantiation the C++ wrapper runs
    the slave script again in its module's ``__dict__`` and then calls ``Py_DECREF`` on that
    *borrowed* dict, so the dict is freed while the module still uses it and a later
    instantiation or garbage collection fails or crashes (PythonFMU issues #228, #229). The
    generated script calls this first: one extra reference per run balances the ``Py_DECREF``.
    """
    import ctypes

    ctypes.pythonapi.Py_IncRef(ctypes.py_object(namespace))


class _UnitsXml(Fmi2Slave):
    """Adds units and output dependencies to pythonfmu's model description."""

    units: dict[str, str]
    depends: dict[str, tuple[str, ...]]

    def to_xml(self, model_options: dict[str, str] | None = None) -> Element:
        root = super().to_xml(model_options or {})
        names = {v.value_reference: v.name for v in self.vars.values()}
        index = {v.name: i + 1 for i, v in enumerate(self.vars.values())}
        used = sorted({u for u in self.units.values() if u})
        if used:
            ud = Element("UnitDefinitions")
            for u in used:
                SubElement(ud, "Unit", attrib={"name": u})
            pos = next(i for i, ch in enumerate(root) if ch.tag == "CoSimulation") + 1
            root.insert(pos, ud)
        for sv in root.iter("ScalarVariable"):
            unit = self.units.get(sv.get("name", ""), "")
            real = sv.find("Real")
            if unit and real is not None:
                real.set("unit", unit)
        for unk in root.iter("Unknown"):
            name = names[int(unk.get("index", "0")) - 1]
            deps = self.depends.get(name, ())
            unk.set("dependencies", " ".join(str(index[d]) for d in deps))
        return root


class BlockSlave(_UnitsXml):
    """A :class:`plant.fmu.blocks.Block` as an FMU. ``CONFIG``: ``block`` (kind),
    ``parameters`` (fixed at export), ``step_s`` (default communication step)."""

    CONFIG: ClassVar[dict[str, Any]] = {}

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        from plant.fmu.blocks import make_block

        cfg = self.CONFIG
        self.block = make_block(cfg["block"], cfg["block"], **cfg.get("parameters", {}))
        self.description = f"hil-calibrate block {cfg['block']}: {self.block.description}"
        self.author = "hil-calibrate"
        self.h_default = float(cfg.get("step_s", 1e-3))
        self.default_experiment = DefaultExperiment(start_time=0.0, step_size=self.h_default)
        self.units = {}
        self.depends = {}
        b = self.block
        for p in b.inputs:
            self._port(p, Fmi2Causality.input, b.u)
        for p in b.outputs:
            self._port(p, Fmi2Causality.output, b.y)
            self.depends[p.name] = tuple(b.feedthrough.get(p.name, ()))
        self.t0 = 0.0
        self._started = False

    def _port(self, p: Any, causality: Fmi2Causality, store: dict[str, float]) -> None:
        self.units[p.name] = p.unit
        setter = (
            (lambda v, n=p.name: store.__setitem__(n, float(v)))
            if causality == Fmi2Causality.input
            else None
        )
        self.register_variable(
            Real(
                p.name,
                causality=causality,
                description=p.description or None,
                start=p.start if causality == Fmi2Causality.input else None,
                getter=lambda n=p.name: store[n],
                setter=setter,
            ),
            nested=False,
        )

    def setup_experiment(
        self, start_time: float, stop_time: float | None = None, tolerance: float | None = None
    ) -> None:
        self.t0 = float(start_time)

    def exit_initialization_mode(self) -> None:
        self.block.start(self.t0, self.h_default)
        self._started = True

    def do_step(self, current_time: float, step_size: float) -> bool:
        b = self.block
        if not math.isclose(step_size, b.h, rel_tol=1e-9):
            if b.k != 0:
                return False  # a fixed-step model: the step size cannot change
            b.start(self.t0, step_size)  # first step: restart with the master's step
        if not math.isclose(current_time, b.time_s, rel_tol=1e-9, abs_tol=1e-12):
            return False
        b.do_step()
        return True


class DieselSlave(_UnitsXml):
    """The diesel engine plant (:class:`plant.executive.Plant`, ``part="engine"``) on a dyno
    in speed mode, as an FMU.

    Inputs: ``speed_demand_rpm`` (dyno speed set-point), ``torque_demand_nm`` (ECU torque
    demand), and per calibration factor ``<factor>_cmd`` with a Boolean ``<factor>_override``
    (false: the ECU's map). Outputs: every measured channel of the engine. Parameters:
    ``seed``, ``noise``.
    ``CONFIG``: ``model`` (preset), ``dt_s`` (base step), ``step_s`` (default communication
    step, a multiple of ``dt_s``).
    """

    CONFIG: ClassVar[dict[str, Any]] = {}

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        from plant import signals
        from plant.executive import Plant

        cfg = self.CONFIG
        self.model_name = cfg.get("model", "pc-2.0")
        self.dt_s = float(cfg.get("dt_s", 1e-3))
        probe = Plant(self.model_name, part="engine", noise=False, dt_s=self.dt_s)
        self.channels = [c for c in probe.channels]
        self.description = f"hil-calibrate diesel plant {self.model_name} (engine on a speed dyno)"
        self.author = "hil-calibrate"
        self.default_experiment = DefaultExperiment(
            start_time=0.0, step_size=float(cfg.get("step_s", 0.01))
        )
        self.units = {}
        self.depends = {}
        self.u: dict[str, float] = {"speed_demand_rpm": 1500.0, "torque_demand_nm": 0.0}
        self.flags: dict[str, bool] = {}
        self.y: dict[str, float] = {}
        self.seed = 0
        self.noise = False

        def unit(n: str) -> str:
            s = signals.BY_NAME.get(n)
            return s.unit if s is not None and s.unit not in ("-", "") else ""

        for n, d in (
            ("speed_demand_rpm", "dyno speed set-point"),
            ("torque_demand_nm", "ECU torque demand"),
        ):
            self.units[n] = unit("speed_rpm" if n == "speed_demand_rpm" else "torque_nm")
            self._real_in(n, d)
        for f in signals.FACTORS:
            self.u[f"{f}_cmd"] = float(signals.BY_NAME[f].low)
            self.units[f"{f}_cmd"] = unit(f)
            self._real_in(f"{f}_cmd", f"{f} when {f}_override is true")
            self.flags[f] = False
            self.register_variable(
                Boolean(
                    f"{f}_override",
                    causality=Fmi2Causality.input,
                    start=False,
                    getter=lambda f=f: self.flags[f],
                    setter=lambda v, f=f: self.flags.__setitem__(f, bool(v)),
                ),
                nested=False,
            )
        self.register_variable(
            Integer(
                "seed",
                causality=Fmi2Causality.parameter,
                variability=Fmi2Variability.fixed,
                start=0,
            )
        )
        self.register_variable(
            Boolean(
                "noise",
                causality=Fmi2Causality.parameter,
                variability=Fmi2Variability.fixed,
                start=False,
            )
        )
        truth = probe.truth()
        for n in self.channels:
            self.y[n] = float(truth[n])
            self.units[n] = unit(n)
            self.register_variable(
                Real(n, causality=Fmi2Causality.output, getter=lambda n=n: self.y[n]), nested=False
            )
            self.depends[n] = ()
        self.plant: Any = None

    def _real_in(self, n: str, desc: str) -> None:
        self.register_variable(
            Real(
                n,
                causality=Fmi2Causality.input,
                description=desc,
                start=self.u[n],
                getter=lambda n=n: self.u[n],
                setter=lambda v, n=n: self.u.__setitem__(n, float(v)),
            ),
            nested=False,
        )

    def exit_initialization_mode(self) -> None:
        from plant.executive import Plant

        self.plant = Plant(
            self.model_name,
            part="engine",
            seed=int(self.seed),
            noise=bool(self.noise),
            dt_s=self.dt_s,
        )
        self._apply()
        self.y.update({n: float(v) for n, v in self.plant.measured().items() if n in self.y})

    def _apply(self) -> None:
        from plant import signals

        on = {f: self.u[f"{f}_cmd"] for f in signals.FACTORS if self.flags[f]}
        off = [f for f in signals.FACTORS if not self.flags[f]]
        self.plant.set_inputs(
            dyno_mode="speed",
            dyno_value=self.u["speed_demand_rpm"],
            torque_demand_nm=self.u["torque_demand_nm"],
            clear_overrides=off,
            overrides=on or None,
        )

    def do_step(self, current_time: float, step_size: float) -> bool:
        n = round(step_size / self.dt_s)
        if n < 1 or abs(n * self.dt_s - step_size) > 1e-9:
            return False  # the communication step must be a multiple of the base step
        self._apply()
        meas = self.plant.step(n)
        y = self.y
        for k in y:
            y[k] = float(meas[k])
        return True
