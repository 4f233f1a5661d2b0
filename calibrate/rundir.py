"""The run directory: where every artefact of a campaign run lives, and how it is read and written.

One place for the layout (file names) and the schemas of the files the calibrate pipeline
hands from stage to stage:

=====================  ======================================================================
``plan.csv`` (+.toml)  the DoE plan and its sidecar (:mod:`plans.io`)
``store.db``           the bench store (:mod:`bench.store`), read via :func:`read_store`
``models/``            the fitted models (:class:`calibrate.fitting.FittedSet`)
``result/``            the optimisation result: ``result.json`` (schema: :func:`result_doc`),
                       ``calibration.json`` (the filled maps), ``pareto.csv``, ``models/``
``calibration.EXT``    the exported calibration files (one per ``[export] formats``)
``validation/``        the drive-cycle validation (:mod:`calibrate.validation`)
``report/``            the HTML report (:mod:`calibrate.report`)
=====================  ======================================================================

A :class:`RunDir` made by :meth:`RunDir.at` uses that layout under one directory (``calibrate
run``); the single-stage commands build one from their own paths (``calibrate fit --store S
--models-dir M`` is ``RunDir(store=S, models=M)``). A path left ``None`` is an artefact the
stage does not have.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from calibrate.jsonio import dumps, to_jsonable
from plant.errors import ConfigError, FormatError

if TYPE_CHECKING:  # pragma: no cover
    from calibrate.campaign import Campaign
    from calibrate.fitting import FittedSet, StoreData
    from calibrate.optimise.campaign import CampaignOptimum
    from plans.plan import Plan

__all__ = [
    "CALIBRATION_FILE",
    "MODELS_DIR",
    "PARETO_FILE",
    "RESULT_FILE",
    "RunDir",
    "calibration_name",
    "read_result_doc",
    "result_doc",
]

#: Layout of a run directory.
PLAN_FILE = "plan.csv"
STORE_FILE = "store.db"
MODELS_DIR = "models"
RESULT_DIR = "result"
VALIDATION_DIR = "validation"
REPORT_DIR = "report"
#: Files of an optimisation result directory.
RESULT_FILE = "result.json"
CALIBRATION_FILE = "calibration.json"
PARETO_FILE = "pareto.csv"
#: File extension of each export format.
_EXT = {"dcm": "dcm", "cdfx": "cdfx", "csv": "csv", "json": "json"}


def calibration_name(fmt: str) -> str:
    """File name of the exported calibration in format ``fmt`` (``calibration.dcm``)."""
    return f"calibration.{_EXT.get(fmt, fmt)}"


def _opt(p: str | os.PathLike[str] | None) -> Path | None:
    return None if p is None else Path(p)


@dataclass(frozen=True)
class RunDir:
    """Paths of a run's artefacts (``None``: the artefact is not part of this run).

    Attributes
    ----------
    root : Path or None
        The run directory (exported calibrations go here).
    plan, store, models, result, validation, report : Path or None
        The artefacts; see the module docstring for their content.
    force : bool
        Replace a ``models`` / ``result`` directory the project did not write (it is moved
        aside, see :func:`calibrate.outputs.guard_directory`); default: refuse.
    """

    root: Path | None = None
    plan: Path | None = None
    store: Path | None = None
    models: Path | None = None
    result: Path | None = None
    validation: Path | None = None
    report: Path | None = None
    force: bool = False

    @classmethod
    def at(cls, root: str | os.PathLike[str], *, force: bool = False) -> RunDir:
        """The standard layout under ``root``."""
        r = Path(root)
        return cls(
            force=force,
            root=r,
            plan=r / PLAN_FILE,
            store=r / STORE_FILE,
            models=r / MODELS_DIR,
            result=r / RESULT_DIR,
            validation=r / VALIDATION_DIR,
            report=r / REPORT_DIR,
        )

    @classmethod
    def of(cls, *, force: bool = False, **paths: str | os.PathLike[str] | None) -> RunDir:
        """A run directory of the given artefact paths (strings accepted, ``None`` kept)."""
        return cls(force=force, **{k: _opt(v) for k, v in paths.items()})

    def with_(self, **paths: str | os.PathLike[str] | None) -> RunDir:
        """A copy with some paths replaced."""
        return replace(self, **{k: _opt(v) for k, v in paths.items()})

    def need(self, what: str) -> Path:
        """The path of artefact ``what``; a clear error when this run has none."""
        p = getattr(self, what)
        if p is None:
            raise ConfigError(f"no {what} path given for this stage", key=what)
        return p

    def check_outputs(self, *kinds: str) -> None:
        """Refuse, before any work, to replace a ``models`` / ``result`` directory the project
        did not write (``ConfigError`` naming it); see :func:`calibrate.outputs.guard_directory`.
        Artefacts this run does not have are skipped."""
        from calibrate.outputs import guard_directory

        for kind in kinds:
            path = getattr(self, kind)
            if path is not None:
                guard_directory(path, kind, force=self.force)

    def calibration_file(self, fmt: str) -> Path:
        """Where the exported calibration in ``fmt`` goes."""
        return self.need("root") / calibration_name(fmt)

    # --- plan --------------------------------------------------------------------------
    def write_plan(self, plan: Plan) -> list[Path]:
        """Write the plan CSV and its sidecar; returns both paths."""
        from calibrate.outputs import sweep_stale
        from plans import io as pio

        target = self.check_plan_output()
        sweep_stale(target)
        sweep_stale(target.with_suffix(".toml"))
        return list(pio.write_plan(plan, target))

    def check_plan_output(self) -> Path:
        """The plan path, refused (``ConfigError``) when it names a directory."""
        target = self.need("plan")
        if target.is_dir() or not target.name or target.name in (".", ".."):
            raise ConfigError(
                f"plan output {str(target)!r} is a directory; give a file name (PLAN.csv)",
                key="plan",
            )
        return target

    def read_plan(self) -> Plan:
        """Read the plan file (``ConfigError`` naming the path when it does not exist)."""
        from plans import io as pio

        p = self.need("plan")
        if not p.exists():
            raise ConfigError(f"plan file {str(p)!r} does not exist", key="plan")
        if not p.is_file() or p.suffix.lower() != ".csv":
            raise ConfigError(
                f"plan file {str(p)!r} is not a plan (a plan is PLAN.csv with its PLAN.toml "
                "sidecar)",
                key="plan",
            )
        return pio.read_plan(p)

    # --- store and models --------------------------------------------------------------
    def read_store(self) -> StoreData:
        """Measurements, operating points, campaign text and meta of the store."""
        from calibrate.fitting import load_store

        return load_store(self.need("store"))

    def write_models(self, fitted: FittedSet) -> Path:
        """Save the fitted models (atomically; refused over a directory the project did not
        write, see :meth:`check_outputs`)."""
        from calibrate.outputs import sweep_stale

        self.check_outputs("models")
        sweep_stale(self.need("models"))
        return fitted.save(self.need("models"))

    def read_models(self) -> FittedSet:
        """Load the fitted models."""
        from calibrate.fitting import FittedSet

        return FittedSet.load(self.need("models"))

    # --- optimisation result -----------------------------------------------------------
    def write_result(
        self, campaign: Campaign, fitted: FittedSet, opt: CampaignOptimum
    ) -> dict[str, Any]:
        """Write the result directory atomically; returns the ``result.json`` document."""
        from calibrate.maps import to_calibration
        from calibrate.outputs import sweep_stale
        from plant.ecu.formats import dump_file
        from plant.fileio import atomic_directory

        self.check_outputs("result")
        sweep_stale(self.need("result"))
        doc = result_doc(campaign, fitted, opt)
        with atomic_directory(self.need("result")) as tmp:
            (tmp / RESULT_FILE).write_text(dumps(doc, indent=1), encoding="utf-8")
            cal = to_calibration(
                opt.maps,
                provenance={
                    "tool": "hil-calibrate optimise",
                    "campaign": campaign.campaign.name,
                    "campaign_hash": campaign.source_hash,
                },
            )
            dump_file(cal, tmp / CALIBRATION_FILE)
            opt.pareto.to_csv(tmp / PARETO_FILE, index=False)
            fitted.save(tmp / MODELS_DIR)
        return doc

    def read_result(self) -> dict[str, Any]:
        """The ``result.json`` document of the result directory."""
        return read_result_doc(self.need("result") / RESULT_FILE)


def result_doc(campaign: Campaign, fitted: FittedSet, opt: CampaignOptimum) -> dict[str, Any]:
    """The ``result.json`` document: campaign identity, settings and predictions per
    operating point, cycle totals, budgets, binding constraints, maps, clamping report."""
    factors = list(fitted.factors)
    points = []
    for row in opt.settings.to_dict("records"):
        resp = {k: {"mean": row[k], "sd": row.get(f"{k}_sd")} for k in fitted.responses if k in row}
        points.append(
            {
                "op_id": row["op_id"],
                "speed_rpm": row["speed_rpm"],
                "torque_nm": row["torque_nm"],
                "weight": row["weight"],
                "settings": {f: row[f] for f in factors},
                "predicted": resp,
            }
        )
    cyc = opt.cycle
    return to_jsonable(
        {
            "campaign": campaign.campaign.name,
            "campaign_hash": campaign.source_hash,
            "objective": campaign.optimisation.objective,
            "method": cyc.method,
            "points": points,
            "totals": cyc.totals,
            "budget": cyc.budget,
            "binding": cyc.binding,
            "smoothness": campaign.optimisation.smoothness,
            "smoothness_penalty": cyc.smoothness_penalty,
            "multiplier": cyc.multiplier,
            "maps": [
                {
                    "label": m.label,
                    "factor": m.factor,
                    "shape": list(m.values.shape),
                    "max_residual": float(abs(m.residuals).max()) if m.residuals.size else 0.0,
                }
                for m in opt.maps
            ],
            "clamped": opt.clamped,
            "models": {
                n: {"model": r.kind, "scope": r.scope, "loo_rmse": r.quality.loo_rmse}
                for n, r in fitted.responses.items()
            },
        }
    )


def read_result_doc(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and check a ``result.json`` (a JSON object with ``campaign`` and ``campaign_hash``).

    Raises
    ------
    FormatError
        Not JSON, not an object, or the identity keys are missing (file and line named).
    """
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise FormatError(f"invalid JSON: {exc.msg}", path=str(p), line=exc.lineno) from None
    except UnicodeDecodeError as exc:
        raise FormatError(f"not UTF-8 text: {exc.reason}", path=str(p)) from None
    if not isinstance(doc, dict):
        raise FormatError("must be a JSON object", path=str(p))
    missing = [
        k
        for k in ("campaign", "campaign_hash")
        if not isinstance(doc.get(k), str) or not doc.get(k)
    ]
    if missing:
        raise FormatError(f"not an optimisation result: missing {', '.join(missing)}", path=str(p))
    return doc


def default_models_dir(store: str | os.PathLike[str]) -> Path:
    """Where ``calibrate fit`` saves the models of ``store`` by default (``<stem>_models``)."""
    p = Path(store)
    return p.with_name(f"{p.stem}_models")
