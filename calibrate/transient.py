"""Transient DoE: controller gains as factors, a scripted manoeuvre per point, responses
from its trace, models, the best gain set, exported as calibration labels.

A *study* file (TOML) names a plant of the family and one of its scenarios
(:mod:`plant.scenario`): the scenario is the test manoeuvre, its ``[[check]]`` values are the
raw responses. The study varies some of the plant's inputs (e.g. the idle PID gains of
``aero-diesel``) over a space-filling design, runs the scenario once per point (the factors set
at t = 0), turns check values into responses (``value * scale + offset``), fits a surrogate
per response, searches the model for the setting that minimises one response subject to
bounds on others (with a margin of model standard deviations, among candidates near stable
measured points), verifies it on the plant (confirmation runs: the next candidates in turn,
up to ``verify_max``, until one meets the bounds) and writes it as calibration labels (DCM /
CDFX / CSV / JSON).

Study format
------------
::

    [study]
    name = "aero-idle-gains"
    model = "aero-diesel"
    scenario = "idle-load-step"      # shipped name or file (relative to the study file)
    seed = 1

    [factors.idle_kp]                # a plant input; label = the calibration label to export
    low = 0.1
    high = 1.0
    label = "AeroIdle_Kp"

    [design]
    kind = "lhs_maximin"             # lhs, lhs_maximin, sobol, halton
    points = 30

    [responses.settle_s]             # from the scenario's check "settling time"
    check = "settling time"
    offset = -1.0                    # response = value * scale + offset

    [responses.overshoot_rpm]        # or defined here, on the trace (scenario check kinds)
    signal = "speed_rpm"
    kind = "max"
    window_s = [4.0, 7.0]
    offset = -800.0

    [model]
    kind = "gp"                      # gp or poly (order)

    [optimisation]
    minimise = "overshoot_rpm"
    constraints = [{response = "settle_s", max = 0.8}]

    [export]
    format = "dcm"

    [bench]                          # calibrate run only (the bench, calibrate.transient_run)
    address = "embedded"             # inproc, or udp:// / can:// of a running lockstep server
                                     # started with the scenario's parameters (--param ...)
    [[limits]]                       # calibrate run only: a hard level ends the manoeuvre
    signal = "speed_rpm"
    hard_high = 1100.0

``calibrate transient`` runs the study in process; ``calibrate run STUDY.toml`` runs it on the
bench over the plant link (:mod:`calibrate.transient_run`).

A point whose check has no value (e.g. the speed never settles) is *unstable*: it is kept in
the result, left out of the fits, and candidates whose nearest measured points are mostly
unstable are not chosen.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from calibrate.campaign import Limit
from plant.errors import ConfigError, FormatError, OptimisationError

log = logging.getLogger(__name__)


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class StudyInfo(_Section):
    name: str = Field(min_length=1)
    model: str
    scenario: str
    seed: int = 0
    description: str = ""


class StudyFactor(_Section):
    low: float = Field(allow_inf_nan=False)
    high: float = Field(allow_inf_nan=False)
    label: str | None = None
    unit: str = ""

    @model_validator(mode="after")
    def _range(self) -> StudyFactor:
        if not self.low < self.high:
            raise ValueError(f"low ({self.low}) must be below high ({self.high})")
        return self


class StudyDesign(_Section):
    kind: Literal["lhs", "lhs_maximin", "sobol", "halton"] = "lhs_maximin"
    points: int = Field(default=30, ge=4, le=2000)


class StudyResponse(_Section):
    """A response: a figure of the manoeuvre's trace, ``value * scale + offset``.

    Either ``check`` names a ``[[check]]`` of the scenario, or the figure is defined here:
    ``signal`` and ``kind`` (the scenario check kinds: mean, min, max, at, first_above,
    first_below, settle, step_max, rise_max), optional ``window_s``, ``level`` / ``band``
    (first_above / first_below / settle) and ``when = [signal, op, value]``.
    """

    check: str | None = None
    signal: str | None = None
    kind: str | None = None
    window_s: tuple[float, float] | None = None
    level: float | None = Field(default=None, allow_inf_nan=False)
    band: float | None = Field(default=None, gt=0, allow_inf_nan=False)
    when: tuple[str, Literal["<", "<=", ">", ">="], float] | None = None
    scale: float = Field(default=1.0, allow_inf_nan=False)
    offset: float = Field(default=0.0, allow_inf_nan=False)
    unit: str = ""

    @model_validator(mode="after")
    def _definition(self) -> StudyResponse:
        from plant.scenario import CHECK_KINDS

        inline = self.signal is not None or self.kind is not None
        if (self.check is None) == (not inline):
            raise ValueError(
                "give either check (a check of the scenario) or signal and kind (a figure of "
                "the trace)"
            )
        if inline:
            if self.signal is None or self.kind is None:
                raise ValueError("an inline response needs both signal and kind")
            if self.kind not in CHECK_KINDS or self.kind == "all":
                raise ValueError(
                    f"kind {self.kind!r} is not one of "
                    + ", ".join(k for k in CHECK_KINDS if k != "all")
                )
            if self.kind in ("first_above", "first_below", "settle") and self.level is None:
                raise ValueError(f"kind {self.kind} needs level")
            if self.kind == "settle" and self.band is None:
                raise ValueError("kind settle needs band")
            if self.window_s is not None and self.window_s[1] < self.window_s[0]:
                raise ValueError("window_s end before start")
        return self

    def as_check(self, name: str) -> Any:
        """The inline definition as a :class:`plant.scenario.Check` (None for ``check``)."""
        if self.check is not None:
            return None
        from plant.scenario import Check

        return Check(
            name,
            str(self.signal),
            str(self.kind),
            self.window_s,
            level=self.level,
            band=self.band,
            when=self.when,
        )


class StudyModel(_Section):
    kind: Literal["gp", "poly"] = "gp"
    order: int = Field(default=2, ge=1, le=3)
    #: output transform per response name (default none), e.g. {settle_s = "log"}
    transforms: dict[str, Literal["none", "log", "boxcox"]] = {}


class StudyBound(_Section):
    response: str
    min: float | None = Field(default=None, allow_inf_nan=False)
    max: float | None = Field(default=None, allow_inf_nan=False)


class StudyOptimisation(_Section):
    minimise: str
    constraints: list[StudyBound] = []
    candidates: int = Field(default=4000, ge=100, le=200000)
    neighbours: int = Field(default=3, ge=1, le=15)
    sigma_margin: float = Field(default=1.0, ge=0.0, le=5.0, allow_inf_nan=False)
    verify_max: int = Field(default=3, ge=1, le=20)


class StudyExport(_Section):
    format: Literal["dcm", "cdfx", "csv", "json"] = "dcm"
    file: str = "gains"


class StudyBench(_Section):
    """``[bench]``: how ``calibrate run`` reaches the plant (the in-process ``calibrate
    transient`` ignores it)."""

    #: embedded (a ``python -m plant serve`` subprocess), inproc (the server in this
    #: process), udp://host:port or can://interface/channel (a running lockstep server)
    address: str = "embedded"
    #: the manoeuvre is timed on the plant's steps: the plant runs in lockstep
    clock: Literal["lockstep"] = "lockstep"
    watchdog_ms: float = Field(default=2000.0, ge=100, le=5000)
    max_retries: int = Field(default=2, ge=0, le=10)
    #: channels kept in the stored trace (default every output); the responses' and
    #: limits' signals are always kept
    channels: list[str] = []

    @model_validator(mode="after")
    def _address(self) -> StudyBench:
        a = self.address
        if not (a == "embedded" or a.startswith(("inproc", "udp://", "can://"))):
            raise ValueError(
                "address must be 'embedded', 'inproc', 'udp://host:port' or "
                "'can://interface/channel'"
            )
        return self


class Study(_Section):
    """A transient DoE study (see the module docstring)."""

    study: StudyInfo
    factors: dict[str, StudyFactor]
    design: StudyDesign = StudyDesign()
    responses: dict[str, StudyResponse]
    model: StudyModel = StudyModel()
    optimisation: StudyOptimisation
    export: StudyExport = StudyExport()
    bench: StudyBench = StudyBench()
    limits: list[Limit] = []
    source: str = "<string>"
    #: SHA-256 and text of the file (set by :func:`loads`; the bench store keeps them)
    source_hash: str = ""
    source_text: str = Field(default="", repr=False)

    @model_validator(mode="after")
    def _names(self) -> Study:
        if not self.factors:
            raise ValueError("factors: at least one factor")
        if not self.responses:
            raise ValueError("responses: at least one response")
        names = [self.optimisation.minimise, *(c.response for c in self.optimisation.constraints)]
        for n in [*names, *self.model.transforms]:
            if n not in self.responses:
                raise ValueError(
                    f"optimisation: {n!r} is not a response; responses: {', '.join(self.responses)}"
                )
        return self


def loads(text: str, source: str = "<string>") -> Study:
    """Parse and validate a study (every problem with its key path)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FormatError(f"not valid TOML: {exc}", path=source) from None
    try:
        digest = hashlib.sha256(text.encode()).hexdigest()
        return Study.model_validate(
            {**doc, "source": source, "source_hash": digest, "source_text": text}
        )
    except ValidationError as exc:
        problems = [
            f"{'.'.join(str(p) for p in e['loc']) or '(top)'}: {e['msg']}" for e in exc.errors()
        ]
        raise ConfigError(
            f"{source}: {len(problems)} problem(s): " + "; ".join(problems), problems=problems
        ) from None


def load_file(path: str | Path) -> Study:
    """Read a study file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise FormatError(f"cannot read study: {exc.strerror}", path=str(p)) from None
    return loads(text, source=str(p))


@dataclasses.dataclass
class StudyResult:
    """Outcome of :func:`run_study`."""

    study: Study
    points: pd.DataFrame  # factors, responses, "stable"
    quality: dict[str, dict[str, float]]  # response -> r2_cv, rmse_cv, n
    best: dict[str, float]  # factor -> value
    predicted: dict[str, float]  # response -> model prediction at best
    measured: dict[str, float]  # response -> verification run at best
    verified: bool  # the verification run meets the constraints
    label_file: Path | None
    wall_s: float
    confirmation_runs: int = 1

    def as_dict(self) -> dict[str, Any]:
        """Plain dict for JSON."""
        return {
            "study": self.study.study.name,
            "model": self.study.study.model,
            "points": len(self.points),
            "unstable_points": int((~self.points["stable"]).sum()),
            "quality": self.quality,
            "best": self.best,
            "predicted": self.predicted,
            "measured": self.measured,
            "verified": self.verified,
            "confirmation_runs": self.confirmation_runs,
            "label_file": str(self.label_file) if self.label_file else None,
            "wall_s": self.wall_s,
        }


def _scenario(study: Study, plant: Any) -> Any:
    from plant.scenario import find_scenario
    from plant.scenario import load_file as load_scenario

    name = study.study.scenario
    base = Path(study.source).parent if study.source != "<string>" else Path(".")
    local = base / name
    sc = load_scenario(
        local if local.suffix and local.is_file() else find_scenario(name, plant.name)
    )
    checks = {c.name for c in sc.checks}
    for rname, r in study.responses.items():
        if r.check is not None and r.check not in checks:
            raise ConfigError(
                f"responses.{rname}: scenario {sc.name!r} has no check {r.check!r}; its checks: "
                f"{', '.join(sorted(checks))}",
                key=f"responses.{rname}",
            )
        for sig in (r.signal, r.when[0] if r.when else None):
            if sig is not None and not _known_signal(plant, sig):
                raise ConfigError(
                    f"responses.{rname}: {sig!r} is not a signal of {plant.name}",
                    key=f"responses.{rname}",
                )
    for i, lim in enumerate(study.limits):
        if not _known_signal(plant, lim.signal, "output"):
            raise ConfigError(
                f"limits[{i}].signal: {lim.signal!r} is not an output of {plant.name}",
                key=f"limits[{i}]",
            )
    for ch in study.bench.channels:
        if not _known_signal(plant, ch, "output"):
            raise ConfigError(
                f"bench.channels: {ch!r} is not an output of {plant.name}", key="bench.channels"
            )
    for fname in study.factors:
        sig = plant.signal(fname)
        if sig.causality != "input":
            raise ConfigError(f"factors.{fname}: not an input of {plant.name}", key=fname)
        f = study.factors[fname]
        if f.low < sig.min or f.high > sig.max:
            raise ConfigError(
                f"factors.{fname}: [{f.low:g}, {f.high:g}] is outside the input's range "
                f"[{sig.min:g}, {sig.max:g}]",
                key=fname,
            )
    return sc


def _known_signal(plant: Any, name: str, causality: str | None = None) -> bool:
    sig = {s.name: s for s in plant.signals()}.get(name)
    return sig is not None and (causality is None or sig.causality == causality)


def response_checks(study: Study, sc: Any) -> dict[str, Any]:
    """Response name -> the :class:`plant.scenario.Check` that measures it on a trace (the
    scenario's check, or the response's own definition)."""
    by_name = {c.name: c for c in sc.checks}
    return {
        name: by_name[r.check] if r.check is not None else r.as_check(name)
        for name, r in study.responses.items()
    }


def responses_from_trace(
    study: Study, checks: dict[str, Any], trace: pd.DataFrame
) -> dict[str, float]:
    """The responses of one manoeuvre from its trace (``value * scale + offset``; NaN when
    the trace has no such figure, e.g. a speed that never settles)."""
    from plant.scenario import evaluate

    names = list(checks)
    results = evaluate(trace, [checks[n] for n in names])
    out = {}
    for name, res in zip(names, results, strict=True):
        r = study.responses[name]
        out[name] = float(res.value) * r.scale + r.offset
    return out


def trace_signals(study: Study, sc: Any) -> set[str]:
    """Signals the responses and limits read (always kept in a stored trace)."""
    need = {c.signal for c in response_checks(study, sc).values()}
    need |= {c.when[0] for c in response_checks(study, sc).values() if c.when}
    need |= {lim.signal for lim in study.limits}
    return need


def _measure(study: Study, sc: Any, plant: Any, setting: dict[str, float]) -> dict[str, float]:
    from plant.scenario import run_scenario

    res = run_scenario(dataclasses.replace(sc, initial={**sc.initial, **setting}), plant)
    return responses_from_trace(study, response_checks(study, sc), res.trace)


def _surrogate(study: Study, response: str, bounds: list[tuple[float, float]]) -> Any:
    tf = study.model.transforms.get(response, "none")
    if study.model.kind == "poly":
        from calibrate.models.poly import PolynomialSurrogate

        return PolynomialSurrogate(order=study.model.order, bounds=bounds, transform=tf)
    from calibrate.models.gp import GaussianProcessSurrogate

    return GaussianProcessSurrogate(bounds=bounds, random_state=study.study.seed, transform=tf)


def _design(study: Study) -> pd.DataFrame:
    from plans.designs import space_filling
    from plans.factors import Factor, FactorSpace

    space = FactorSpace(
        [Factor(n, f.low, f.high, f.unit or None) for n, f in study.factors.items()]
    )
    rng = np.random.default_rng(study.study.seed)
    coded = space_filling(study.design.kind, len(space), study.design.points, rng, options={})
    return space.to_physical(coded, snap=False)


def _fit_all(study: Study, pts: pd.DataFrame) -> tuple[dict[str, Any], dict[str, dict]]:
    from calibrate.models.quality import kfold_predict, r2, rmse

    names = list(study.factors)
    bounds = [(f.low, f.high) for f in study.factors.values()]
    ok = pts[pts["stable"]]
    models, quality = {}, {}
    for rname in study.responses:
        X, y = ok[names].to_numpy(), ok[rname].to_numpy()
        m = _surrogate(study, rname, bounds).fit(X, y)
        cv = kfold_predict(m, X, y, folds=min(5, len(y)), seed=study.study.seed)
        models[rname] = m
        quality[rname] = {"n": len(y), "r2_cv": r2(y, cv), "rmse_cv": rmse(y, cv)}
    return models, quality


def _choose(study: Study, pts: pd.DataFrame, models: dict[str, Any]) -> list[tuple[dict, dict]]:
    """Candidates by increasing predicted objective that meet every bound (with
    ``sigma_margin`` model standard deviations to spare) and whose nearest measured points
    are mostly stable; at most ``verify_max``, at least 0.05 apart in the unit box."""
    names = list(study.factors)
    lo = np.array([f.low for f in study.factors.values()])
    hi = np.array([f.high for f in study.factors.values()])
    rng = np.random.default_rng(study.study.seed + 1)
    cand = lo + rng.uniform(size=(study.optimisation.candidates, len(names))) * (hi - lo)
    pred, sd = {}, {}
    for r, m in models.items():
        mu, s = m.predict(cand, return_std=True)
        pred[r], sd[r] = np.asarray(mu), np.asarray(s)
    k_sd = study.optimisation.sigma_margin
    ok = np.ones(len(cand), dtype=bool)
    for c in study.optimisation.constraints:
        if c.max is not None:
            ok &= pred[c.response] + k_sd * sd[c.response] <= c.max
        if c.min is not None:
            ok &= pred[c.response] - k_sd * sd[c.response] >= c.min
    # nearest-neighbour stability in the unit box
    meas = (pts[names].to_numpy() - lo) / (hi - lo)
    unit = (cand - lo) / (hi - lo)
    k = min(study.optimisation.neighbours, len(meas))
    d = np.linalg.norm(unit[:, None, :] - meas[None, :, :], axis=2)
    near = np.argsort(d, axis=1)[:, :k]
    ok &= pts["stable"].to_numpy()[near].mean(axis=1) > 0.5
    if not ok.any():
        bounds = ", ".join(c.response for c in study.optimisation.constraints)
        raise OptimisationError(
            f"study {study.study.name}: no candidate meets the bounds on {bounds}",
            binding=[c.response for c in study.optimisation.constraints],
        )
    order = np.argsort(np.where(ok, pred[study.optimisation.minimise], np.inf))
    chosen: list[int] = []
    for i in order[: int(ok.sum())]:
        if all(np.linalg.norm(unit[i] - unit[j]) >= 0.05 for j in chosen):
            chosen.append(int(i))
        if len(chosen) == study.optimisation.verify_max:
            break
    return [
        (
            {n: float(cand[i, j]) for j, n in enumerate(names)},
            {r: float(p[i]) for r, p in pred.items()},
        )
        for i in chosen
    ]


def _meets(study: Study, measured: dict[str, float]) -> bool:
    ok = all(math.isfinite(v) for v in measured.values())
    for c in study.optimisation.constraints:
        v = measured[c.response]
        ok = ok and (c.max is None or v <= c.max) and (c.min is None or v >= c.min)
    return bool(ok)


def _export(study: Study, best: dict[str, float], out_dir: Path) -> Path | None:
    from plant.ecu.caldata import CalibrationData
    from plant.ecu.formats import dump_file

    labels = [
        CalibrationData.value_label(f.label, best[n], unit=f.unit, long_name=f"DoE: {n}")
        for n, f in study.factors.items()
        if f.label
    ]
    if not labels:
        return None
    cal = CalibrationData(
        labels,
        provenance={"tool": "calibrate transient", "study": study.study.name},
    )
    ext = {"dcm": ".dcm", "cdfx": ".cdfx", "csv": ".csv", "json": ".json"}[study.export.format]
    return dump_file(cal, out_dir / f"{study.export.file}{ext}", study.export.format)


def run_study(
    study: Study,
    plant: Any = None,
    *,
    out_dir: str | Path | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> StudyResult:
    """Run a transient DoE study (see the module docstring).

    Parameters
    ----------
    study : Study
        From :func:`load_file` / :func:`loads`.
    plant : PlantModel, optional
        Default ``get_plant(study.study.model)``.
    out_dir : path-like, optional
        Where the labels (and ``points.csv``) are written; nothing is written when None.
    progress : callable, optional
        ``progress(done, total)`` after each design point.

    Raises
    ------
    ConfigError
        A factor that is not an input of the plant (or outside its range), a response that
        names no check of the scenario.
    OptimisationError
        No candidate meets the bounds.
    """
    t0 = time.perf_counter()
    if plant is None:
        from plant.family import get_plant

        plant = get_plant(study.study.model)
    sc = _scenario(study, plant)
    design = _design(study)
    rows = []
    for k, row in enumerate(design.to_dict("records")):
        resp = _measure(study, sc, plant, row)
        rows.append({**row, **resp, "stable": all(math.isfinite(v) for v in resp.values())})
        if progress is not None:
            progress(k + 1, len(design))
    pts = pd.DataFrame(rows)
    models, quality = _fit_all(study, pts)
    # confirmation runs: the best candidates in turn until one meets the bounds on the plant
    tried = []
    for best, predicted in _choose(study, pts, models):
        measured = _measure(study, sc, plant, best)
        tried.append((best, predicted, measured))
        if _meets(study, measured):
            break
    best, predicted, measured = tried[-1]
    verified = _meets(study, measured)
    label_file = None
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        from plant.fileio import atomic_write_text

        atomic_write_text(out / "points.csv", pts.to_csv(index=False, float_format="%.6g"))
        label_file = _export(study, best, out)
    return StudyResult(
        study,
        pts,
        quality,
        best,
        predicted,
        measured,
        verified,
        label_file,
        time.perf_counter() - t0,
        confirmation_runs=len(tried),
    )
