"""The campaign file (TOML): schema, validation and loading.

A campaign file names the plant, the factors and constraints, the operating points, the design,
the limits, the bench settings, the responses, the models, the optimisation, the maps, the
export and the validation. It is validated once at load (pydantic) and every problem is
reported with its key path and reason.

Loaders in layers: :func:`load_file` -> :func:`load` -> :func:`loads`.

Each section is its own model class; the package that consumes a section owns its class.
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from itertools import pairwise
from pathlib import Path
from typing import IO, Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    field_validator,
    model_validator,
)

from plant.errors import ConfigError
from plant.signals import BY_NAME as _SIGNALS

Finite = Annotated[float, Field(allow_inf_nan=False)]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CampaignInfo(_Section):
    """``[campaign]``: name and master seed."""

    name: str = Field(min_length=1)
    seed: int = 0
    description: str = ""


class PlantSection(_Section):
    """``[plant]``: which plant and how to reach it."""

    model: str = "pc-2.0"
    address: str = "embedded"
    clock: Literal["realtime", "fast", "lockstep"] = "fast"
    cal: str | None = None
    # the embedded plant server (address "embedded") only:
    max_speedup: Finite = Field(default=100.0, ge=0)
    stream_hz: Finite = Field(default=20.0, gt=0, le=1000)
    watchdog_ms: Finite = Field(default=5000.0, ge=100, le=5000)
    # an FMU as the plant (plant.fmu): the file (relative to the campaign file), the signal
    # map (project signal -> FMU variable, or {input = ..., output = ...}), start values
    fmu: str | None = None
    signals: dict[str, str | dict[Literal["input", "output"], str]] = {}
    fmu_start: dict[str, Finite] = {}
    fmu_step_s: Finite | None = Field(default=None, gt=0)
    # how the factors reach the ECU: the plant link's override commands, or XCP (DOWNLOAD to
    # the ECU's labels, measurement by DAQ); xcp = "HOST:PORT" of a udp:// / can:// plant's ECU
    calibration: Literal["overrides", "xcp"] = "overrides"
    xcp: str | None = None
    # through XCP: the ECU's dedicated override labels, or the set-point map cells around
    # the operating point (an ECU without override labels)
    xcp_factors: Literal["override", "map"] = "override"

    @model_validator(mode="after")
    def _xcp_keys(self) -> PlantSection:
        if self.xcp is not None:
            from plant.link.transport_udp import parse_hostport

            if self.calibration != "xcp":
                raise ValueError("xcp = 'HOST:PORT' is only used with calibration = 'xcp'")
            try:
                parse_hostport(self.xcp)
            except ValueError as exc:
                raise ValueError(f"xcp: {exc}") from None
        if self.calibration != "xcp":
            return self
        if self.fmu is not None:
            raise ValueError("calibration = 'xcp' needs the plant's own ECU; an FMU has no XCP")
        if self.address.startswith(("udp://", "can://")) and self.xcp is None:
            raise ValueError(
                f"calibration = 'xcp' with address {self.address!r} needs xcp = 'HOST:PORT' "
                "(the plant's XCP on Ethernet: calibrate plant serve --xcp HOST:PORT)"
            )
        return self

    @model_validator(mode="after")
    def _fmu_keys(self) -> PlantSection:
        if self.fmu is None and (self.signals or self.fmu_start or self.fmu_step_s):
            raise ValueError('signals, fmu_start and fmu_step_s need fmu = "MODEL.fmu"')
        if self.fmu is not None and not self.signals:
            raise ValueError(
                "fmu needs [plant.signals]: the factors and responses as FMU variables"
            )
        return self

    @field_validator("address")
    @classmethod
    def _address(cls, v: str) -> str:
        if v == "embedded" or v.startswith(("udp://", "can://", "inproc")):
            return v
        raise ValueError(
            "must be 'embedded', 'inproc', 'udp://host:port' or 'can://interface/channel'"
        )


class Factor(_Section):
    """``[factors.<signal>]``: one DoE factor, named after the signal it sets."""

    low: Finite
    high: Finite
    unit: str | None = None
    step: Finite | None = Field(default=None, gt=0)
    levels: list[Finite] | None = None

    @model_validator(mode="after")
    def _range(self) -> Factor:
        if not self.low < self.high:
            raise ValueError(f"low ({self.low}) must be below high ({self.high})")
        if self.step is not None and self.levels is not None:
            raise ValueError("give either step or levels, not both")
        if self.step is not None:
            n = (self.high - self.low) / self.step
            if abs(n - round(n)) > 1e-9 * max(1.0, abs(n)):
                raise ValueError(
                    f"step {self.step} does not divide the range {self.low}..{self.high}"
                )
        if self.levels is not None:
            if len(self.levels) < 2:
                raise ValueError("levels needs at least two values")
            if any(not self.low <= lv <= self.high for lv in self.levels):
                raise ValueError("every level must lie within low..high")
        return self


class LinearConstraint(_Section):
    """``[[constraints]]`` with ``kind = "linear"``: sum(coef * factor) <= / >= bound."""

    kind: Literal["linear"] = "linear"
    name: str | None = None
    coefficients: dict[str, Finite]
    upper: Finite | None = None
    lower: Finite | None = None

    @model_validator(mode="after")
    def _bound(self) -> LinearConstraint:
        if self.upper is None and self.lower is None:
            raise ValueError("a linear constraint needs 'upper' and/or 'lower'")
        if not self.coefficients:
            raise ValueError("a linear constraint needs at least one coefficient")
        return self


class TableConstraint(_Section):
    """``[[constraints]]`` with ``kind = "table"``: factor between curves of another variable."""

    kind: Literal["table"]
    name: str | None = None
    factor: str
    over: str
    breakpoints: list[Finite]
    low: list[Finite] | None = None
    high: list[Finite] | None = None

    @model_validator(mode="after")
    def _shape(self) -> TableConstraint:
        n = len(self.breakpoints)
        bp = self.breakpoints
        if n < 2 or any(not a < b for a, b in pairwise(bp)):
            raise ValueError("breakpoints must be at least two strictly increasing values")
        for side in ("low", "high"):
            vals = getattr(self, side)
            if vals is not None and len(vals) != n:
                raise ValueError(f"'{side}' has {len(vals)} values, breakpoints has {n}")
        if self.low is None and self.high is None:
            raise ValueError("a table constraint needs 'low' and/or 'high'")
        return self


def _constraint_kind(value: Any) -> str:
    if isinstance(value, dict):
        return str(value.get("kind", "linear"))
    return str(getattr(value, "kind", "linear"))


Constraint = Annotated[
    Annotated[LinearConstraint, Tag("linear")] | Annotated[TableConstraint, Tag("table")],
    Discriminator(_constraint_kind),
]


class OperatingPoint(_Section):
    """``[[operating_points]]``: an explicit speed/torque point with its weight."""

    speed_rpm: Finite = Field(gt=0)
    torque_nm: Finite
    weight: Finite = Field(default=1.0, ge=0)
    name: str | None = None


class OperatingGrid(_Section):
    """``[operating_grid]``: a speed x torque grid of operating points (equal weights)."""

    speed_rpm: list[Finite]
    torque_nm: list[Finite]


class OperatingCycle(_Section):
    """``[operating_cycle]``: k weighted operating points clustered from a drive cycle.

    The cycle is simulated on the campaign's plant model; samples below ``min_torque_nm`` or
    ``min_speed_rpm`` (motoring, idle) are left out; weights are shares of dwell time.
    """

    cycle: str = "wltc3b"
    points: int = Field(default=8, ge=1, le=200)
    min_torque_nm: Finite = 0.0
    min_speed_rpm: Finite = Field(default=0.0, ge=0)


class Design(_Section):
    """``[design]``: the DoE design per operating point (local) or over all (global)."""

    type: str = "lhs_maximin"
    points: int = Field(default=30, ge=1)
    scope: Literal["local", "global"] = "local"
    model_order: int = Field(default=2, ge=1, le=3)
    center_points: int = Field(default=0, ge=0)
    candidates: int = Field(default=10000, ge=10)
    #: local scope: measure the start calibration's own settings at every operating point
    #: (the centre point of the trust region; needed by relative ``[targets]``)
    start_point: bool = False
    #: local scope, per factor: half-width of the trust region around the start calibration's
    #: setting at each operating point (physical units). The point's factor range is the
    #: intersection of ``[factors]`` low..high with start +/- this.
    trust_region: dict[str, Annotated[float, Field(gt=0, allow_inf_nan=False)]] = Field(
        default_factory=dict
    )
    options: dict[str, Any] = Field(default_factory=dict)
    #: global scope: speed / torque ranges [low, high] (default: the operating points' range)
    ranges: dict[Literal["speed_rpm", "torque_nm"], list[Finite]] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _known(self) -> Design:
        from plans.catalogue import check_options  # data only, cheap to import

        try:
            check_options(self.type, self.options)
        except ValueError as exc:
            raise ValueError(str(exc).removeprefix("design.type: ")) from None
        for k, v in self.ranges.items():
            if len(v) != 2 or not v[0] < v[1]:
                raise ValueError(f"ranges.{k} must be [low, high] with low < high")
        return self


class Limit(_Section):
    """``[[limits]]``: warn / soft / hard levels, high and low, for one measured signal."""

    signal: str
    warn_high: Finite | None = None
    soft_high: Finite | None = None
    hard_high: Finite | None = None
    warn_low: Finite | None = None
    soft_low: Finite | None = None
    hard_low: Finite | None = None
    persistence_s: Finite = Field(default=0.2, ge=0)
    hysteresis: Finite = Field(default=0.0, ge=0)

    @model_validator(mode="after")
    def _order(self) -> Limit:
        highs = [v for v in (self.warn_high, self.soft_high, self.hard_high) if v is not None]
        lows = [v for v in (self.warn_low, self.soft_low, self.hard_low) if v is not None]
        if not highs and not lows:
            raise ValueError("a limit needs at least one level")
        if highs != sorted(highs):
            raise ValueError("high levels must satisfy warn_high <= soft_high <= hard_high")
        if lows != sorted(lows, reverse=True):
            raise ValueError("low levels must satisfy warn_low >= soft_low >= hard_low")
        return self


class SteadyTolerance(_Section):
    """Steady-state tolerance of one watched channel."""

    range: Finite = Field(gt=0)
    slope_per_s: Finite = Field(gt=0)


class BenchSection(_Section):
    """``[bench]``: operating-point control, steady state and retries."""

    hold: Literal["torque", "fuel"] = "torque"
    torque_tol_nm: Finite = Field(default=2.0, gt=0)
    settle_s: Finite = Field(default=3.0, ge=0)
    window_s: Finite = Field(default=3.0, gt=0)
    measure_s: Finite = Field(default=2.0, gt=0)
    timeout_s: Finite = Field(default=60.0, gt=0)
    ramp_per_s: dict[str, Finite] = Field(default_factory=dict)
    steady: dict[str, SteadyTolerance] = Field(default_factory=dict)
    max_attempts: int = Field(default=3, ge=1)
    max_retries: int = Field(default=2, ge=0)
    trace_hz: Finite = Field(default=10.0, gt=0)
    approach_steps: int = Field(default=2, ge=1, le=50)
    dwell_s: Finite = Field(default=0.5, ge=0)
    recover_s: Finite = Field(default=10.0, gt=0)
    speed_tol_rpm: Finite = Field(default=20.0, gt=0)
    trim_gain_per_s: Finite = Field(default=1.5, gt=0)
    safe_speed_rpm: Finite = Field(default=1000.0, gt=0)
    safe_torque_nm: Finite = 0.0
    control_period_s: Finite = Field(default=0.05, gt=0)
    # distribute the points over this many Dask workers (bench.distributed); None: serial
    workers: int | None = Field(default=None, ge=1, le=256)

    @field_validator("ramp_per_s", "steady")
    @classmethod
    def _known_signals(cls, v: dict[str, Any]) -> dict[str, Any]:
        unknown = [k for k in v if k not in _SIGNALS]
        if unknown:
            raise ValueError(f"unknown signal(s) {', '.join(map(repr, unknown))}")
        return v

    @model_validator(mode="after")
    def _timing(self) -> BenchSection:
        need = self.settle_s + self.window_s + self.measure_s
        if self.timeout_s < need:
            raise ValueError(
                f"timeout_s ({self.timeout_s}) is shorter than settle_s + "
                f"window_s + measure_s ({need})"
            )
        return self


class ResponsesSection(_Section):
    """``[responses]``: which measured signals are modelled, with optional transforms."""

    signals: list[str] = Field(
        default_factory=lambda: ["fuel_kg_h", "nox_g_h", "soot_g_h", "t_exh_c", "pcp_bar"]
    )
    transform: dict[str, Literal["none", "log", "boxcox"]] = Field(default_factory=dict)


class ModelSection(_Section):
    """``[model]``: surrogate type and selection."""

    type: Literal["auto", "gp", "poly", "rbf"] = "auto"
    scope: Literal["local", "global"] = "global"
    cv_folds: int = Field(default=5, ge=2)
    exclude_outliers: bool = False
    options: dict[str, Any] = Field(default_factory=dict)


class ResponseBound(_Section):
    """An upper and/or lower bound on a predicted response."""

    max: Finite | None = None
    min: Finite | None = None


class OptimisationSection(_Section):
    """``[optimisation]``: objective, limits, cycle budget and smoothness."""

    objective: str = "fuel_kg_h"
    constraints: dict[str, ResponseBound] = Field(default_factory=dict)
    budget: dict[str, Finite] = Field(default_factory=dict)
    margin_sigma: Finite = Field(default=0.0, ge=0)
    smoothness: Finite = Field(default=0.0, ge=0)
    #: bench validation rounds: measure the optimum, refit, back off by the measured miss
    validate_rounds: int = Field(default=0, ge=0, le=20)
    #: cycle acceptance rounds (with ``[targets]``): drive the validate cycles with the maps,
    #: re-scale the budgets by the measured miss and re-optimise, at most this many times
    gate_rounds: int = Field(default=4, ge=1, le=20)
    starts: int = Field(default=8, ge=1)
    pareto_points: int = Field(default=8, ge=2)


class MapsSection(_Section):
    """``[maps]``: ECU map breakpoints and the label of each factor's map."""

    speed_rpm: list[Finite] = Field(default_factory=list)
    torque_nm: list[Finite] = Field(default_factory=list)
    labels: dict[str, str] = Field(default_factory=dict)
    smoothing: Finite = Field(default=1e-3, ge=0)
    #: "baseline": fill as baseline map + a smooth correction that fades away from the
    #: operating points (cells no operating point informs keep the baseline); "none": fill
    #: from the operating points alone (extrapolating).
    prior: Literal["baseline", "none"] = "baseline"
    prior_weight: Finite = Field(default=1e-2, gt=0)
    #: per factor: maximum |slope| per rpm (``speed_rpm``) and per Nm (``torque_nm``)
    gradient_limits: dict[
        str,
        dict[Literal["speed_rpm", "torque_nm"], Annotated[float, Field(gt=0, allow_inf_nan=False)]],
    ] = Field(default_factory=dict)
    #: per factor: +1 non-decreasing / -1 non-increasing along ``speed_rpm`` / ``torque_nm``
    monotonic: dict[str, dict[Literal["speed_rpm", "torque_nm"], Literal[-1, 1]]] = Field(
        default_factory=dict
    )

    @field_validator("speed_rpm", "torque_nm")
    @classmethod
    def _increasing(cls, v: list[float]) -> list[float]:
        if any(not a < b for a, b in pairwise(v)):
            raise ValueError("breakpoints must be strictly increasing")
        return v


class ExportSection(_Section):
    """``[export]``: formats written by ``calibrate run``."""

    formats: list[Literal["dcm", "cdfx", "csv", "json"]] = Field(
        default_factory=lambda: ["dcm", "cdfx"]
    )


class ValidateSection(_Section):
    """``[validate]``: drive cycles for verification (shipped names or CSV files)."""

    cycle: str = "wltc3b"
    #: every cycle the calibration is driven on (and, with ``[targets]``, must pass);
    #: default ``[cycle]``
    cycles: list[str] = Field(default_factory=list)
    baseline: str | None = None

    def cycle_list(self) -> list[str]:
        """The validate cycles (``cycles``, or ``[cycle]`` when not given)."""
        return list(self.cycles) or [self.cycle]


#: cycle figures a target may name -> the steady-state response that carries it
TARGET_RESPONSES: dict[str, str] = {
    "nox_mg_km": "nox_g_h",
    "soot_mg_km": "soot_g_h",
    "fuel_l_100km": "fuel_kg_h",
    "co2_g_km": "fuel_kg_h",
}


class TargetBound(_Section):
    """A cycle target: ``max`` / ``min`` as a number or ``"<factor> * start"``."""

    max: Finite | str | None = None
    min: Finite | str | None = None

    @field_validator("max", "min")
    @classmethod
    def _expr(cls, v: Any) -> Any:
        if isinstance(v, str):
            parse_relative(v)
        return v

    @model_validator(mode="after")
    def _one(self) -> TargetBound:
        if self.max is None and self.min is None:
            raise ValueError("a target needs 'max' and/or 'min'")
        return self

    def resolve(self, start: float) -> tuple[float | None, float | None]:
        """``(min, max)`` in the figure's unit, relative ones against ``start``."""

        def one(v: Any) -> float | None:
            if v is None:
                return None
            return parse_relative(v) * start if isinstance(v, str) else float(v)

        return one(self.min), one(self.max)


def parse_relative(text: str) -> float:
    """The factor of ``"0.75 * start"`` (also ``"start"``, ``"75 % * start"`` is refused)."""
    t = text.replace(" ", "")
    if t == "start":
        return 1.0
    head, sep, tail = t.partition("*")
    if sep and tail == "start":
        try:
            k = float(head)
        except ValueError:
            k = float("nan")
        if math.isfinite(k) and k > 0:
            return k
    raise ValueError(
        f"{text!r} is not a number or '<positive factor> * start' (e.g. '0.75 * start')"
    )


class TargetsSection(BaseModel):
    """``[targets]``: cycle-level targets of the calibration.

    Keys are cycle figures (``nox_mg_km``, ``soot_mg_km``, ``fuel_l_100km``, ``co2_g_km``)
    applying to every validate cycle; a sub-table named after a cycle overrides them there::

        [targets]
        nox_mg_km = { max = "0.75 * start" }
        [targets.nedc]
        nox_mg_km = { max = "0.9 * start" }
    """

    model_config = ConfigDict(extra="allow", frozen=True)

    def figures(self) -> dict[str, TargetBound]:
        """The common targets."""
        return {
            k: TargetBound.model_validate(v)
            for k, v in (self.model_extra or {}).items()
            if k in TARGET_RESPONSES
        }

    def for_cycle(self, cycle: str) -> dict[str, TargetBound]:
        """The targets on ``cycle``: common ones with that cycle's overrides."""
        out = self.figures()
        extra = self.model_extra or {}
        for key, over in extra.items():
            if key not in TARGET_RESPONSES and _cycle_key(key) == _cycle_key(cycle):
                out.update({k: TargetBound.model_validate(v) for k, v in over.items()})
        return out

    @model_validator(mode="after")
    def _check(self) -> TargetsSection:
        problems = []
        for key, v in (self.model_extra or {}).items():
            tables = {key: v} if key in TARGET_RESPONSES else v
            if isinstance(v, dict) and v and set(v) <= {"max", "min"}:
                tables = {key: v}
            if not isinstance(tables, dict):
                problems.append(
                    f"{key}: not a cycle figure ({', '.join(TARGET_RESPONSES)}) "
                    "nor a table of a cycle's targets"
                )
                continue
            for name, bound in tables.items():
                where = name if key == name else f"{key}.{name}"
                if name not in TARGET_RESPONSES:
                    problems.append(
                        f"{where}: unknown cycle figure (known: {', '.join(TARGET_RESPONSES)})"
                    )
                    continue
                try:
                    TargetBound.model_validate(bound)
                except ValidationError as exc:
                    msg = exc.errors()[0]["msg"].removeprefix("Value error, ")
                    problems.append(f"{where}: {msg}")
        if problems:
            raise ValueError("; ".join(problems))
        return self

    def __bool__(self) -> bool:
        return bool(self.model_extra)


def _cycle_key(name: str) -> str:
    return Path(name).stem if name.lower().endswith(".csv") else name


class Campaign(_Section):
    """A whole campaign file."""

    campaign: CampaignInfo
    plant: PlantSection = PlantSection()
    factors: dict[str, Factor]
    constraints: list[Constraint] = Field(default_factory=list)
    operating_points: list[OperatingPoint] = Field(default_factory=list)
    operating_grid: OperatingGrid | None = None
    operating_cycle: OperatingCycle | None = None
    design: Design = Design()
    limits: list[Limit] = Field(default_factory=list)
    bench: BenchSection = BenchSection()
    responses: ResponsesSection = ResponsesSection()
    model: ModelSection = ModelSection()
    optimisation: OptimisationSection = OptimisationSection()
    maps: MapsSection = MapsSection()
    export: ExportSection = ExportSection()
    validate_: ValidateSection = Field(default=ValidateSection(), alias="validate")
    targets: TargetsSection = TargetsSection()

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    #: SHA-256 of the file's text (set by :func:`loads`).
    source_hash: str = Field(default="", exclude=True)
    #: The file's text and where it was read from (set by :func:`loads` / :func:`load_file`).
    source_text: str = Field(default="", exclude=True, repr=False)
    source_path: str = Field(default="", exclude=True)

    @model_validator(mode="after")
    def _cross(self) -> Campaign:
        problems: list[str] = []
        if not self.factors:
            problems.append("factors: at least one factor is needed")
        for name in self.factors:
            if name not in _SIGNALS:
                problems.append(f"factors.{name}: not a signal name")
        known = set(self.factors) | {"speed_rpm", "torque_nm"}
        for i, c in enumerate(self.constraints):
            names = list(c.coefficients) if isinstance(c, LinearConstraint) else [c.factor, c.over]
            for n in names:
                if n not in known:
                    problems.append(
                        f"constraints[{i}]: unknown factor {n!r} "
                        f"(factors: {', '.join(sorted(self.factors))})"
                    )
        sources = sum(
            bool(x) for x in (self.operating_points, self.operating_grid, self.operating_cycle)
        )
        if sources > 1:
            problems.append(
                "give only one of [[operating_points]], [operating_grid], [operating_cycle]"
            )
        for i, lim in enumerate(self.limits):
            if lim.signal not in _SIGNALS:
                problems.append(f"limits[{i}].signal: unknown signal {lim.signal!r}")
        for s in self.responses.signals:
            if s not in _SIGNALS:
                problems.append(f"responses.signals: unknown signal {s!r}")
        for s in (
            list(self.optimisation.constraints)
            + list(self.optimisation.budget)
            + [self.optimisation.objective]
        ):
            if s not in self.responses.signals:
                problems.append(f"optimisation: {s!r} is not among responses.signals")
        for s in self.maps.labels:
            if s not in self.factors:
                problems.append(f"maps.labels.{s}: not a factor")
        pl = self.plant
        if (pl.calibration, pl.xcp_factors) == ("xcp", "map") and (
            "fuel_mg" in self.factors or self.bench.hold == "fuel"
        ):
            problems.append(
                "plant.xcp_factors = 'map': fuel_mg has no set-point map (factor fuel_mg "
                "or hold = 'fuel' need xcp_factors = 'override')"
            )
        for s in self.design.trust_region:
            if s not in self.factors:
                problems.append(f"design.trust_region.{s}: not a factor")
        for name in {TARGET_RESPONSES[k] for k in self._target_names()}:
            if name not in self.responses.signals:
                problems.append(
                    f"targets: needs {name!r} among responses.signals (it carries the target)"
                )

        if problems:
            raise ValueError("; ".join(problems))
        return self

    def _target_names(self) -> set[str]:
        names = set(self.targets.figures())
        for c in self.validate_.cycle_list():
            names |= set(self.targets.for_cycle(c))
        return names

    def operating_variables(self) -> tuple[str, ...]:
        """The operating variables of this campaign (speed and torque)."""
        return ("speed_rpm", "torque_nm")


def loads(text: str, *, source: str = "<string>") -> Campaign:
    """Parse and validate campaign TOML ``text``.

    Raises
    ------
    ConfigError
        With every problem found, each naming its key path and the reason.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    try:
        camp = Campaign.model_validate(data)
    except ValidationError as exc:
        problems = []
        for err in exc.errors():
            loc = ".".join(
                str(p)
                for p in err["loc"]
                if not str(p).startswith(("function-after", "tagged-union"))
            )
            msg = err["msg"].removeprefix("Value error, ")
            if loc:
                problems.append(f"{loc}: {msg}")
            else:  # whole-campaign checks join their problems with "; "
                problems.extend(msg.split("; "))
        head = problems[0] if len(problems) == 1 else f"{len(problems)} problems"
        raise ConfigError(f"{source}: {head}", problems=problems, key=_first_key(exc)) from None
    digest = hashlib.sha256(text.encode()).hexdigest()
    return camp.model_copy(update={"source_hash": digest, "source_text": text})


def _first_key(exc: ValidationError) -> str | None:
    errors = exc.errors()
    if errors and errors[0]["loc"]:
        return str(errors[0]["loc"][0])
    return None


def load(fp: IO[str], *, source: str = "<stream>") -> Campaign:
    """Read a campaign from an open text stream."""
    return loads(fp.read(), source=source)


def load_file(path: str | Path) -> Campaign:
    """Read and validate a campaign file."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"campaign file {str(p)!r} does not exist")
    with p.open(encoding="utf-8") as fp:
        camp = load(fp, source=str(p))
    return _cycle_files_beside(camp, p.parent).model_copy(update={"source_path": str(p)})


def _cycle_files_beside(camp: Campaign, base: Path) -> Campaign:
    """The campaign with its relative CSV cycle paths (``[validate] cycle(s)``,
    ``[operating_cycle] cycle``) taken relative to the campaign file's folder, as its FMU is,
    so a campaign runs the same from any working directory."""

    def beside(name: str) -> str:
        if name.lower().endswith(".csv") and not Path(name).is_absolute():
            return str(base / name)
        return name

    val = camp.validate_
    val = val.model_copy(
        update={"cycle": beside(val.cycle), "cycles": [beside(c) for c in val.cycles]}
    )
    update: dict[str, Any] = {"validate_": val}
    if camp.operating_cycle is not None:
        oc = camp.operating_cycle
        update["operating_cycle"] = oc.model_copy(update={"cycle": beside(oc.cycle)})
    return camp.model_copy(update=update)


def is_finite(x: float) -> bool:
    """True when ``x`` is a finite float (helper for section validators)."""
    return math.isfinite(x)


EXAMPLES_DIR = Path(__file__).with_name("examples")


def example_path(name: str = "reference") -> Path:
    """Path of a shipped example campaign (``calibrate/examples/<name>.toml``)."""
    return EXAMPLES_DIR / f"{name}.toml"
