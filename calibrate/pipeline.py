"""The calibration pipeline: one function per stage over one loaded campaign and one run directory.

``plan -> bench -> fit -> optimise -> export -> validate -> report``; :func:`run` chains them
(``calibrate run``), and each ``calibrate <stage>`` command is a thin argument parser around
one of them. Stages exchange Python objects, not argv strings or stdout: the campaign is
loaded once (:func:`load_campaign`) and handed to every stage, and the artefacts are read and
written by :class:`calibrate.rundir.RunDir`. Each stage returns a dataclass whose
``as_dict()`` is the stage command's ``--json`` object.

Stages that are re-run resume: :func:`run` keeps an existing plan, the bench store resumes
where it stopped, and the later stages are redone from the store.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from calibrate import campaign as cmp
from calibrate.rundir import RunDir
from plant.errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    from calibrate.exporting import ExportResult
    from calibrate.fitting import FittedSet, StoreData
    from calibrate.optimise.campaign import CampaignOptimum
    from calibrate.validation import ValidationReport
    from plans.plan import Plan

log = logging.getLogger(__name__)

__all__ = [
    "BenchOutcome",
    "FitOutcome",
    "OptimiseOutcome",
    "PlanCheck",
    "PlanOutcome",
    "RunOutcome",
    "ValidateOutcome",
    "augment_plan",
    "bench",
    "campaign_from_store",
    "check_plan_file",
    "export",
    "fit",
    "load_campaign",
    "optimise",
    "plan",
    "report",
    "run",
    "validate",
    "with_seed",
]

#: Called with a one-line message when a stage of :func:`run` starts.
StageLog = Callable[[str], None]


# --- campaign --------------------------------------------------------------------------------
#: Largest campaign file read (a campaign is a page of settings; beyond this it is a mistake).
MAX_CAMPAIGN_BYTES = 2_000_000


def load_campaign(path: str | Path) -> cmp.Campaign:
    """Read and validate a campaign file (its text and path are kept on the campaign).

    Raises
    ------
    ConfigError
        No such file, a file larger than :data:`MAX_CAMPAIGN_BYTES`, or an invalid campaign
        (every problem listed).
    """
    p = Path(path)
    if p.exists() and not p.is_file():
        raise ConfigError(f"campaign file {str(p)!r} is not a regular file", key="campaign")
    if p.is_file() and p.stat().st_size > MAX_CAMPAIGN_BYTES:
        raise ConfigError(
            f"campaign file {str(p)!r} is {p.stat().st_size / 1e6:.1f} MB; at most "
            f"{MAX_CAMPAIGN_BYTES / 1e6:.0f} MB are read (is it a campaign file?)",
            key="campaign",
        )
    try:
        return cmp.load_file(p)
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"campaign file {str(p)!r} is not UTF-8 text (byte {exc.start}: {exc.reason})",
            key="campaign",
        ) from None


def with_seed(campaign: cmp.Campaign, seed: int | None) -> cmp.Campaign:
    """The campaign with ``[campaign] seed`` replaced (unchanged when ``seed`` is None)."""
    if seed is None:
        return campaign
    info = campaign.campaign.model_copy(update={"seed": int(seed)})
    return campaign.model_copy(update={"campaign": info})


def campaign_from_store(text: str) -> cmp.Campaign:
    """The campaign kept in a store: its TOML source (older stores kept a JSON dump)."""
    import json

    try:
        return cmp.loads(text, source="<campaign in store>")
    except ConfigError as toml_error:
        try:
            doc = json.loads(text)
        except json.JSONDecodeError:
            raise toml_error from None
    try:
        return cmp.Campaign.model_validate(doc)
    except ValueError as exc:
        raise ConfigError(f"the campaign kept in the store is unusable: {exc}") from None


# --- plan ------------------------------------------------------------------------------------
@dataclass
class PlanOutcome:
    """A plan made (or augmented) by :func:`plan` / :func:`augment_plan`."""

    campaign: cmp.Campaign
    plan: Plan
    files: list[Path] | None = None
    plot: Path | None = None

    @property
    def stages(self) -> list[int]:
        return sorted(int(x) for x in self.plan.points["stage"].unique())

    def as_dict(self) -> dict[str, Any]:
        p, q = self.plan, self.plan.meta["quality"]
        return {
            "campaign": self.campaign.campaign.name,
            "design": p.meta["design"],
            "scope": p.scope,
            "seed": p.meta["seed"],
            "n_points": len(p),
            "n_operating_points": int(p.points["op_id"].nunique()),
            "model_order": p.meta["parameters"]["model_order"],
            "quality": q["summary"],
            "per_op": q["per_op"],
            "files": None if self.files is None else [str(f) for f in self.files],
            "plot": None if self.plot is None else str(self.plot),
            "stages": self.stages,
            "notes": p.meta.get("notes", {}),
        }


@dataclass
class PlanCheck:
    """An existing plan file found to match the campaign (:func:`check_plan_file`)."""

    campaign: cmp.Campaign
    path: Path
    plan: Plan

    def as_dict(self) -> dict[str, Any]:
        return {
            "campaign": self.campaign.campaign.name,
            "plan": str(self.path),
            "ok": True,
            "n_points": len(self.plan),
            "stages": sorted(self.plan.points["stage"].unique()),
            "quality": self.plan.meta.get("quality", {}).get("summary", {}),
        }


def _finish_plan(
    campaign: cmp.Campaign, rundir: RunDir, p: Plan, plot: str | Path | None
) -> PlanOutcome:
    from calibrate import planning

    files = rundir.write_plan(p) if rundir.plan is not None else None
    drawn = planning.plot_plan(p, plot, seed=campaign.campaign.seed) if plot else None
    return PlanOutcome(campaign, p, files, None if drawn is None else Path(drawn))


def plan(campaign: cmp.Campaign, rundir: RunDir, *, plot: str | Path | None = None) -> PlanOutcome:
    """Make the campaign's DoE plan; write it to ``rundir.plan`` when set, and a pair plot."""
    from calibrate import planning

    if rundir.plan is not None:
        rundir.check_plan_output()  # before the work
    return _finish_plan(campaign, rundir, planning.plan_from_campaign(campaign), plot)


def check_plan_file(campaign: cmp.Campaign, path: str | Path) -> PlanCheck:
    """Read a plan file and check it against the campaign (``PlanError`` naming every problem)."""
    from calibrate import planning

    p = RunDir.of(plan=path).read_plan()
    planning.check_plan(p, campaign)
    return PlanCheck(campaign, Path(path), p)


def augment_plan(
    campaign: cmp.Campaign,
    rundir: RunDir,
    existing: str | Path,
    *,
    new: int = 10,
    method: str = "maximin",
    infeasible: Sequence[int] = (),
    plot: str | Path | None = None,
) -> PlanOutcome:
    """Staged DoE: add a stage of ``new`` points to the plan file ``existing``."""
    from calibrate import planning
    from plans.augment import augment

    if rundir.plan is not None:
        rundir.check_plan_output()
    old = check_plan_file(campaign, existing).plan
    with planning.single_threaded_blas():
        p = augment(
            old,
            new,
            method=method,
            infeasible=list(infeasible) or None,
            constraints=planning.constraints(campaign),
            model_order=campaign.design.model_order,
            seed=campaign.campaign.seed,
        )
    return _finish_plan(campaign, rundir, p, plot)


# --- bench -----------------------------------------------------------------------------------
@dataclass
class BenchOutcome:
    """What the bench run did: the runner's summary (counts, rates, store, plant)."""

    summary: dict[str, Any]

    @property
    def counts(self) -> dict[str, int]:
        return self.summary["counts"]

    @property
    def complete(self) -> bool:
        """Every point of the plan has a final status (none pending or running)."""
        return self.counts.get("pending", 0) + self.counts.get("running", 0) == 0

    def as_dict(self) -> dict[str, Any]:
        return self.summary


def bench(
    campaign: cmp.Campaign,
    rundir: RunDir,
    *,
    address: str | None = None,
    limit_points: int | None = None,
    force_new: bool = False,
    progress: bool | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
) -> BenchOutcome:
    """Run (or resume) the plan on the plant into ``rundir.store``.

    The plan is ``rundir.plan`` when set (checked against the campaign before the plant is
    touched), else made from the campaign. ``workers`` / ``scheduler``: distribute the points
    over a Dask cluster (:mod:`bench.distributed`; default the campaign's ``[bench]
    workers``, else serial).
    """
    from bench.runner import run_campaign
    from calibrate import planning
    from calibrate.benchspec import bench_spec

    p = rundir.read_plan() if rundir.plan is not None else planning.plan_from_campaign(campaign)
    planning.check_plan(p, campaign)
    summary = run_campaign(
        bench_spec(campaign, campaign.source_text or None),
        p,
        rundir.need("store"),
        address=address,
        limit_points=limit_points,
        force_new=force_new,
        progress=progress,
        workers=workers,
        scheduler=scheduler,
    )
    return BenchOutcome(summary)


# --- fit -------------------------------------------------------------------------------------
def _short(h: object) -> str:
    return str(h)[:12] if h else "unknown"


#: Campaign sections the measurements of a store depend on: a store measured under other
#: settings of these is another campaign's data.
MEASURED_SECTIONS = ("plant", "factors", "operating_points", "operating_grid", "operating_cycle")


def check_store_identity(campaign: cmp.Campaign, data: StoreData, store: Path) -> None:
    """Refuse a store measured for another campaign: another name, or other settings the
    measurements depend on (:data:`MEASURED_SECTIONS`: plant, factors and their bounds,
    operating points). A campaign file that differs elsewhere (optimisation, maps, targets)
    fits the same data: a warning."""
    name, digest = data.meta.get("name"), data.meta.get("hash")
    if not digest or digest == campaign.source_hash:
        return
    problems = []
    if name and name != campaign.campaign.name:
        problems.append(f"it was measured for campaign {name!r}")
    try:
        stored = campaign_from_store(data.campaign_text)
    except ConfigError:
        stored = None
    if stored is not None:
        for sec in MEASURED_SECTIONS:
            if _dump(getattr(stored, sec)) != _dump(getattr(campaign, sec)):
                problems.append(f"its [{sec}] differs from the campaign file's")
    if not problems:
        log.warning(
            "the campaign file differs from the one store %s was measured with (sha256 %s, "
            "the file %s) outside the measured settings",
            store,
            _short(digest),
            _short(campaign.source_hash),
        )
        return
    where = campaign.source_path or campaign.campaign.name
    raise ConfigError(
        f"store {str(store)!r} does not belong to {where!r}: "
        + "; ".join(problems)
        + " (use the store's own campaign file, or none: the one kept in the store)",
        problems=problems,
        key="campaign",
    )


def _dump(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _dump(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_dump(x) for x in v]
    return v.model_dump() if hasattr(v, "model_dump") else v


def check_models_identity(campaign: cmp.Campaign, fitted: FittedSet, where: Path | None) -> None:
    """Refuse models fitted for another campaign, other factors or other factor bounds."""
    problems = []
    name = fitted.meta.get("campaign")
    if name and name != campaign.campaign.name:
        problems.append(f"they were fitted for campaign {name!r}, not {campaign.campaign.name!r}")
    if set(fitted.factors) != set(campaign.factors):
        problems.append(
            f"their factors {', '.join(fitted.factors)} are not the campaign's "
            f"({', '.join(campaign.factors)})"
        )
    for f, (lo, hi) in fitted.factor_bounds.items():
        c = campaign.factors.get(f)
        if c is not None and (abs(c.low - lo) > 1e-9 or abs(c.high - hi) > 1e-9):
            problems.append(
                f"factor {f}: fitted for {lo:g}..{hi:g}, the campaign has {c.low:g}..{c.high:g}"
            )
    if problems:
        raise ConfigError(
            f"models {str(where)!r} do not belong to this campaign: " + "; ".join(problems),
            problems=problems,
            key="models",
        )
    h = fitted.meta.get("campaign_hash")
    if h and campaign.source_hash and h != campaign.source_hash:
        log.warning("models %s were fitted with another version of the campaign file", where)


@dataclass
class FitOutcome:
    """The fitted models, the campaign they were fitted for and the store they came from."""

    fitted: FittedSet
    campaign: cmp.Campaign
    store: StoreData
    models_dir: Path | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "campaign": self.campaign.campaign.name,
            "campaign_hash": self.campaign.source_hash,
            "models_dir": None if self.models_dir is None else str(self.models_dir),
            "responses": self.fitted.quality_table(),
            "feasibility_classifier": self.fitted.feasibility is not None,
        }


def fit(campaign: cmp.Campaign | None, rundir: RunDir, *, kfold: bool = True) -> FitOutcome:
    """Fit one model per response to the measurements of ``rundir.store``.

    ``campaign`` None: the campaign kept in the store. The models are saved to
    ``rundir.models`` when set.
    """
    from calibrate.fitting import fit_responses

    rundir.check_outputs("models")
    data = rundir.read_store()
    camp = campaign if campaign is not None else campaign_from_store(data.campaign_text)
    if campaign is not None:
        check_store_identity(campaign, data, rundir.need("store"))
    factors = list(data.meta.get("factors") or camp.factors)
    unknown = [f for f in factors if f not in camp.factors]
    if unknown:
        raise ConfigError(f"store factors {unknown} are not factors of the campaign")
    fitted = fit_responses(
        data.measurements,
        factors,
        camp.responses.signals,
        camp.model,
        transforms=camp.responses.transform,
        operating_points=data.operating_points,
        factor_bounds={f: (camp.factors[f].low, camp.factors[f].high) for f in factors},
        seed=camp.campaign.seed,
        kfold=kfold,
        meta={
            "campaign": camp.campaign.name,
            "campaign_hash": camp.source_hash,
            "store": str(rundir.store),
        },
    )
    if rundir.models is not None:
        rundir.write_models(fitted)
    return FitOutcome(fitted, camp, data, rundir.models)


# --- optimise --------------------------------------------------------------------------------
@dataclass
class OptimiseOutcome:
    """The optimum, the models it was found on, and the ``result.json`` document written."""

    doc: dict[str, Any]
    optimum: CampaignOptimum
    fitted: FittedSet
    output: Path

    def as_dict(self) -> dict[str, Any]:
        return {**self.doc, "output": str(self.output)}


def optimise(
    campaign: cmp.Campaign,
    rundir: RunDir,
    *,
    fitted: FittedSet | None = None,
    pareto: bool = True,
    validate: int = 0,
    address: str | None = None,
    progress: bool | None = None,
) -> OptimiseOutcome:
    """Optimise the weighted cycle, fill the maps and write ``rundir.result``.

    The models: ``fitted`` when given, else those saved in ``rundir.models`` when set, else
    fitted from ``rundir.store`` now. ``validate = N``: up to N validation rounds on the bench
    (``address``, default the campaign's plant): the optimum is measured (a side store next to
    the store), added to the data, the models refitted and a measured miss backed off; the
    rounds are recorded in ``result.json`` under ``validation``.
    """
    from calibrate.optimise.campaign import optimise_campaign

    rundir.check_outputs("result")
    if validate < 0:
        raise ConfigError(f"validate must be >= 0 rounds, got {validate}", key="validate")
    if validate:
        return _optimise_validated(
            campaign, rundir, validate, pareto=pareto, address=address, progress=progress
        )
    if fitted is None:
        if rundir.models is not None:
            fitted = rundir.read_models()
        else:
            fitted = fit(campaign, rundir.with_(models=None), kfold=False).fitted
    check_models_identity(campaign, fitted, rundir.models)
    opt = optimise_campaign(fitted, campaign, pareto=pareto)
    doc = rundir.write_result(campaign, fitted, opt)
    return OptimiseOutcome(doc, opt, fitted, rundir.need("result"))


def _optimise_validated(
    campaign: cmp.Campaign,
    rundir: RunDir,
    rounds: int,
    *,
    pareto: bool,
    address: str | None,
    progress: bool | None,
) -> OptimiseOutcome:
    from calibrate.cycle_run import bench_measure
    from calibrate.jsonio import dumps
    from calibrate.optimise.campaign import optimise_with_validation
    from plant.fileio import atomic_write_text

    sd = rundir.read_store()
    store = rundir.need("store")
    measure = bench_measure(
        campaign,
        campaign.source_text or sd.campaign_text,
        sd.operating_points,
        store.parent,
        address=address,
        progress=progress,
    )
    opt, _data, history = optimise_with_validation(
        sd.measurements,
        campaign,
        measure,
        rounds=rounds,
        pareto=pareto,
        operating_points=sd.operating_points,
    )
    doc = rundir.write_result(campaign, opt.fitted, opt)
    doc["validation"] = [
        {
            "round": h.round,
            "points_used": h.points_used,
            "predicted": h.predicted,
            "measured": h.measured,
            "violations": h.violations,
            "validated": h.validated,
        }
        for h in history
    ]
    atomic_write_text(rundir.need("result") / "result.json", dumps(doc, indent=1))
    return OptimiseOutcome(doc, opt, opt.fitted, rundir.need("result"))


# --- export ----------------------------------------------------------------------------------
def export(
    campaign: cmp.Campaign, rundir: RunDir, *, formats: Sequence[str] | None = None
) -> list[ExportResult]:
    """Write the result's calibration in every ``[export] formats`` (or ``formats``) into
    ``rundir.root`` as ``calibration.<ext>``, refusing a result of another campaign."""
    from calibrate.exporting import export as export_one

    return [
        export_one(rundir.need("result"), rundir.calibration_file(fmt), fmt, campaign=campaign)
        for fmt in (formats if formats is not None else campaign.export.formats)
    ]


# --- validate --------------------------------------------------------------------------------
@dataclass
class ValidateOutcome:
    """The drive-cycle comparison and the files written for it."""

    report: ValidationReport
    plots: list[Path] | None = None
    saved: list[Path] | None = None

    def as_dict(self) -> dict[str, Any]:
        d = self.report.as_dict()
        if self.plots is not None:
            d["plots"] = [str(f) for f in self.plots]
        if self.saved is not None:
            d["saved"] = [str(f) for f in self.saved]
        return d

    def summary(self) -> dict[str, dict[str, Any]]:
        """Cycle figures per run (``new``, ``baseline``)."""
        keys = ("fuel_l_100km", "co2_g_km", "nox_mg_km", "soot_mg_km", "t_exh_max_c")
        return {r.name: {k: r.summary.get(k) for k in keys} for r in self.report.runs}


def _load_calibration(value: str | Path) -> Any:
    """A calibration file, or the calibration of a result directory."""
    path = Path(value)
    if path.is_dir():
        from calibrate.exporting import load_result

        return load_result(path).calibration
    if not path.exists():
        raise FileNotFoundError(f"calibration {str(value)!r} does not exist")
    from plant.ecu.formats import load_file

    return load_file(path)


def validate(
    campaign: cmp.Campaign | None,
    rundir: RunDir,
    *,
    calibration: str | Path | None = None,
    baseline: str | Path | None = None,
    cycle: str | None = None,
    model: str | None = None,
    seed: int = 0,
    plot: str | Path | None = None,
) -> ValidateOutcome:
    """Drive the cycle with the new calibration and the baseline; compare them.

    ``calibration`` defaults to ``rundir.result``. The campaign (when given) supplies the
    ``[[limits]]``, the ``[validate]`` cycle and baseline (relative to the campaign file) and
    the plant model. The report is saved into ``rundir.validation`` when set.
    """
    from calibrate.validation import plot_traces
    from calibrate.validation import validate as run_cycles

    limits: list[Any] = []
    if campaign is not None:
        limits = list(campaign.limits)
        cycle = cycle or campaign.validate_.cycle_list()[0]
        model = model or campaign.plant.model
        if baseline is None and campaign.validate_.baseline:
            baseline = Path(campaign.source_path).parent / campaign.validate_.baseline
    cal_path = calibration if calibration is not None else rundir.need("result")
    new = _load_calibration(cal_path)
    base = _load_calibration(baseline) if baseline is not None else None
    if model is None:
        model = getattr(new, "provenance", {}).get("model", "pc-2.0")
    rep = run_cycles(
        new, baseline=base, cycle=cycle or "wltc3b", model=model, limits=limits, seed=seed
    )
    rep.runs[0].source = str(cal_path)
    if baseline is not None:
        rep.runs[1].source = str(baseline)
    plots = plot_traces(rep, plot) if plot is not None else None
    saved = rep.save(rundir.validation) if rundir.validation is not None else None
    return ValidateOutcome(rep, plots, saved)


# --- report ----------------------------------------------------------------------------------
def report(rundir: RunDir) -> dict[str, Any]:
    """Write the HTML report of the store, result and validation of ``rundir`` into
    ``rundir.report``; returns ``{"path", "figures", "sections", ...}``."""
    from calibrate.report import build_report

    target = rundir.need("report")
    if os.path.lexists(target) and not target.is_dir():
        raise ConfigError(
            f"report output {str(target)!r} exists and is not a directory; give a directory",
            key="report",
        )
    cycle = rundir.root / "cycle.json" if rundir.root is not None else None
    return build_report(
        rundir.need("store"),
        rundir.need("report"),
        result=rundir.result,
        validation=rundir.validation,
        cycle=cycle if cycle is not None and cycle.is_file() else None,
    )


# --- the whole loop --------------------------------------------------------------------------
@dataclass
class RunOutcome:
    """Everything :func:`run` did; :meth:`as_dict` is ``calibrate run --json``."""

    campaign: cmp.Campaign
    rundir: RunDir
    stages: dict[str, float] = field(default_factory=dict)
    plan: PlanOutcome | None = None
    bench: BenchOutcome | None = None
    fit: FitOutcome | None = None
    optimise: OptimiseOutcome | None = None
    exports: list[ExportResult] = field(default_factory=list)
    validation: ValidateOutcome | None = None
    report: dict[str, Any] | None = None
    #: with ``[targets]``: the cycle calibration's summary (:mod:`calibrate.cycle_run`)
    cycle: dict[str, Any] | None = None

    @property
    def complete(self) -> bool:
        return self.report is not None or self.cycle is not None

    @property
    def accepted(self) -> bool | None:
        """With ``[targets]``: whether the calibration met them (None without targets)."""
        return None if self.cycle is None else bool(self.cycle["accepted"])

    def files(self) -> list[str]:
        r = self.rundir
        if not self.complete:
            return [str(r.plan), str(r.store)]
        if self.cycle is not None:
            rep = [str(self.report.get("path"))] if self.report else []
            return [str(r.plan), str(r.store), *self.cycle.get("files", []), *rep]
        return [
            str(r.plan),
            str(r.store),
            str(r.models),
            str(r.result),
            *(str(e.path) for e in self.exports),
            str(r.validation),
            str((self.report or {}).get("path", Path(str(r.report)) / "report.html")),
        ]

    def as_dict(self) -> dict[str, Any]:
        s: dict[str, Any] = {
            "campaign": self.campaign.campaign.name,
            "output": str(self.rundir.root),
            "stages": self.stages,
        }
        if self.plan is not None:
            s["plan"] = self.plan.as_dict()
        if self.bench is not None:
            b = self.bench.summary
            s["bench"] = {
                "counts": b["counts"],
                "ran": b.get("ran", 0),
                "points_per_min": b.get("points_per_min"),
                "wall_s": b.get("wall_s"),
            }
        if not self.complete:
            s["complete"] = False
            s["files"] = self.files()
            return s
        if self.cycle is not None:
            c = {k: v for k, v in self.cycle.items() if k != "files"}
            s["cycle"] = c
            s["accepted"] = self.accepted
            s["validate"] = {
                f"{Path(name).stem} {which}": {k: v[which] for k, v in figs.items()}
                for name, figs in c["cycles"].items()
                for which in ("start", "new")
            }
            s["files"] = self.files()
            s["complete"] = True
            s["wall_s"] = round(sum(self.stages.values()), 2)
            return s
        assert self.fit is not None and self.optimise is not None and self.validation is not None
        s["models"] = [
            {k: r.get(k) for k in ("response", "model", "scope", "n", "rmse", "r2", "loo_rmse")}
            for r in self.fit.fitted.quality_table()
        ]
        d = self.optimise.doc
        s["optimise"] = {
            "totals": d.get("totals"),
            "budget": d.get("budget"),
            "binding": d.get("binding"),
        }
        s["validate"] = self.validation.summary()
        s["files"] = self.files()
        s["complete"] = True
        s["wall_s"] = round(sum(self.stages.values()), 2)
        return s


def run(
    campaign: cmp.Campaign,
    rundir: RunDir,
    *,
    address: str | None = None,
    limit_points: int | None = None,
    progress: bool | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    on_stage: StageLog | None = None,
) -> RunOutcome:
    """The whole loop into ``rundir`` (standard layout): plan (kept when it exists), bench
    (resumed), and once every point is measured fit, optimise, export, validate, report."""
    out = RunOutcome(campaign, rundir)
    say = on_stage or (lambda msg: None)

    def timed(name: str, what: str, fn: Callable[[], Any]) -> Any:
        say(f"[{name}] {what}")
        log.info("stage %s: %s", name, what)
        t0 = time.perf_counter()
        res = fn()
        out.stages[name] = round(time.perf_counter() - t0, 2)
        return res

    from calibrate.outputs import guard_run_directory

    root = rundir.need("root")
    guard_run_directory(root, force=rundir.force)
    rundir.check_outputs("models", "result")  # refused here, before anything is written
    created = not root.exists()
    root.mkdir(parents=True, exist_ok=True)
    try:
        with run_cluster(campaign, workers, scheduler) as client:
            bench_opts = {
                "address": address,
                "limit_points": limit_points,
                "progress": progress,
                # the bench stage joins the run's cluster (its workers keep their plants)
                "workers": None if client is not None else workers,
                "scheduler": client.scheduler.address if client is not None else scheduler,
            }
            return _run_stages(campaign, rundir, out, timed, say, bench_opts)
    except BaseException:
        if created and not any(root.iterdir()):
            root.rmdir()  # the run failed before it wrote anything: leave no empty directory
        raise


@contextlib.contextmanager
def run_cluster(
    campaign: cmp.Campaign, workers: int | None, scheduler: str | None
) -> Iterator[Any]:
    """The run's one Dask cluster, shared by the bench, fit and dense-search stages (made
    theirs with :func:`calibrate.parallel.using`) and closed at the end: ``workers`` (default
    ``[bench] workers``) local worker processes, or the scheduler at ``scheduler``. Neither:
    None, every stage serial, Dask not imported."""
    from calibrate import parallel

    n = workers if workers is not None else campaign.bench.workers
    if n is None and not scheduler:
        with parallel.using(None):
            yield None
        return
    from bench.distributed import connect_cluster

    with connect_cluster(n, scheduler) as client, parallel.using(client):
        yield client


def _run_stages(
    campaign: cmp.Campaign,
    rundir: RunDir,
    out: RunOutcome,
    timed: Callable[[str, str, Callable[[], Any]], Any],
    say: StageLog,
    bench_opts: dict[str, Any],
) -> RunOutcome:
    """The stages of :func:`run`; ``bench_opts`` are :func:`bench`'s keyword arguments."""
    if rundir.need("plan").exists():
        out.stages["plan"] = 0.0
    else:
        out.plan = timed("plan", f"plan -> {rundir.plan}", lambda: plan(campaign, rundir))
    out.bench = timed(
        "bench",
        f"bench {rundir.plan} -> {rundir.store}",
        lambda: bench(campaign, rundir, **bench_opts),
    )
    if not out.bench.complete:
        return out
    if campaign.targets:
        return _run_cycle(
            campaign,
            rundir,
            out,
            timed,
            say,
            address=bench_opts["address"],
            progress=bench_opts["progress"],
        )
    out.fit = timed("fit", f"fit -> {rundir.models}", lambda: fit(campaign, rundir))
    out.optimise = timed(
        "optimise",
        f"optimise -> {rundir.result}",
        lambda: optimise(campaign, rundir, fitted=out.fit.fitted if out.fit else None),
    )
    out.exports = timed(
        "export", "export " + ", ".join(campaign.export.formats), lambda: export(campaign, rundir)
    )
    out.validation = timed(
        "validate", f"validate -> {rundir.validation}", lambda: validate(campaign, rundir)
    )
    out.report = timed("report", f"report -> {rundir.report}", lambda: report(rundir))
    return out


def _run_cycle(
    campaign: cmp.Campaign,
    rundir: RunDir,
    out: RunOutcome,
    timed: Callable[[str, str, Callable[[], Any]], Any],
    say: StageLog,
    *,
    address: str | None,
    progress: bool | None,
) -> RunOutcome:
    """With ``[targets]``: cycle calibration (validation rounds, acceptance gate), report."""
    from calibrate.cycle_run import run_cycle_stages, validation_dir

    out.cycle = timed(
        "cycle",
        "optimise for the targets, validate on the bench, gate on the validate cycles",
        lambda: run_cycle_stages(
            campaign,
            rundir,
            address=address,
            progress=progress,
            say=lambda m: say(f"[cycle] {m}"),
        ),
    )
    if out.accepted:
        from calibrate.cycle_run import cyclecal

        main = cyclecal.cycles_of(campaign)[0]
        rd = rundir.with_(validation=validation_dir(rundir, main))
        out.report = timed("report", f"report -> {rundir.report}", lambda: report(rd))
    return out
