"""``calibrate run STUDY.toml``: a transient DoE campaign through the bench, end to end.

The stages of the steady-state loop, for a campaign whose test is a scripted manoeuvre
(:mod:`calibrate.transient` has the file format):

``plan``
    the space-filling design -> ``DIR/plan.csv`` (kept when it exists and matches).
``bench``
    :func:`bench.transient.run_transient`: per point the plant (embedded ``python -m plant
    serve --clock lockstep`` by default, over the UDP link) is restarted, the point's factors
    set and the manoeuvre run; trace, responses and evidence go into ``DIR/store.db`` in one
    transaction per point. Re-running resumes; with ``--limit-points`` the run stops early
    and says so.
``fit``
    the responses are recomputed from the stored traces by the campaign's response
    definitions (so a changed definition needs no new measurements), one surrogate each ->
    ``DIR/points.csv``, ``DIR/models/quality.json``.
``optimise``
    the models saved (``DIR/models/<response>.json`` + ``.npz``); up to ``verify_max``
    candidates that meet the bounds with the least predicted objective are measured on the
    bench (side store ``DIR/confirm-<hash>.db``) and the first of them (in predicted order)
    that meets the bounds there is chosen -> ``DIR/result/result.json``.
``export``
    the chosen setting as calibration labels -> ``DIR/<file>.<ext>``.
``validate``
    the exported file loaded by the plant's ECU, the manoeuvre run with it and with the
    baseline calibration -> ``DIR/validation.json`` (figures of both, bounds met, objective
    better than the baseline).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from calibrate import transient as tr
from plant.errors import ConfigError, StoreError

log = logging.getLogger(__name__)

__all__ = ["TransientRunOutcome", "is_transient_file", "run", "transient_spec"]


def is_transient_file(path: str | Path) -> bool:
    """True when ``path`` is a transient campaign (a TOML file with a ``[study]`` table and
    no ``[campaign]`` table); False for anything else (the campaign loader reports it)."""
    p = Path(path)
    try:
        if not p.is_file() or p.stat().st_size > 2_000_000:
            return False
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return False
    return isinstance(doc.get("study"), dict) and "campaign" not in doc


@dataclass
class TransientRunOutcome:
    """What :func:`run` did; :meth:`as_dict` is ``calibrate run --json``."""

    study: tr.Study
    root: Path
    stages: dict[str, float] = field(default_factory=dict)
    n_points: int = 0
    bench: dict[str, Any] | None = None
    quality: dict[str, dict[str, float]] | None = None
    result: dict[str, Any] | None = None
    label_file: Path | None = None
    validation: dict[str, Any] | None = None

    @property
    def complete(self) -> bool:
        return self.validation is not None

    @property
    def verified(self) -> bool | None:
        return None if self.result is None else bool(self.result["verified"])

    def as_dict(self) -> dict[str, Any]:
        s: dict[str, Any] = {
            "campaign": self.study.study.name,
            "kind": "transient",
            "model": self.study.study.model,
            "scenario": self.study.study.scenario,
            "output": str(self.root),
            "stages": self.stages,
            "plan": {"n_points": self.n_points},
            "complete": self.complete,
        }
        if self.bench is not None:
            b = self.bench
            s["bench"] = {
                k: b.get(k) for k in ("counts", "ran", "points_per_min", "wall_s", "plant")
            }
        if self.quality is not None:
            s["models"] = self.quality
        if self.result is not None:
            s["optimise"] = self.result
            s["verified"] = self.verified
        if self.label_file is not None:
            s["labels"] = str(self.label_file)
        if self.validation is not None:
            s["validate"] = self.validation
        files = [self.root / "plan.csv", self.root / "store.db"]
        if self.complete:
            files += [self.root / "points.csv", self.root / "models", self.root / "result"]
            files += [self.label_file, self.root / "validation.json"]
        s["files"] = [str(f) for f in files if f is not None]
        s["wall_s"] = round(sum(self.stages.values()), 2)
        return s


# --- plan ------------------------------------------------------------------------------------
def plan_frame(study: tr.Study) -> pd.DataFrame:
    """The plan: the design's points with the store's columns (one operating point, 0: the
    manoeuvre; speed and torque 0 as the store needs them)."""
    design = tr._design(study).reset_index(drop=True)
    n = len(design)
    head = pd.DataFrame(
        {
            "point_id": np.arange(n),
            "op_id": 0,
            "order": np.arange(n),
            "stage": 0,
            "speed_rpm": 0.0,
            "torque_nm": 0.0,
        }
    )
    return pd.concat([head, design], axis=1)


def _plan(study: tr.Study, root: Path) -> pd.DataFrame:
    from plant.fileio import atomic_write_text

    new = plan_frame(study)
    path = root / "plan.csv"
    if not path.exists():
        atomic_write_text(path, new.to_csv(index=False, float_format="%.17g"))
        return new
    old = pd.read_csv(path)
    cols = list(new.columns)
    same = list(old.columns) == cols and len(old) == len(new)
    if same:
        same = np.allclose(old[cols].to_numpy(float), new[cols].to_numpy(float), rtol=1e-12)
    if not same:
        raise ConfigError(
            f"{path} holds another plan than the campaign's design ([design], [factors] or "
            "the seed changed); run into a new directory",
            key="plan",
        )
    return old


# --- bench -----------------------------------------------------------------------------------
def transient_spec(study: tr.Study, plant: Any, sc: Any) -> Any:
    """The bench's view of the campaign (:class:`bench.transient.TransientSpec`)."""
    from bench.settings import CampaignRecord, FactorRange, PlantSpec
    from bench.transient import TransientSettings, TransientSpec
    from calibrate.benchspec import limit_specs

    serve: list[str] = []
    for name, v in sc.parameters.items():
        if isinstance(v, str):
            raise ConfigError(
                f"scenario parameter {name} = {v!r}: the served plant takes numbers",
                key=name,
            )
        serve += ["--param", f"{name}={float(v)!r}"]
    keep = tuple(dict.fromkeys([*study.bench.channels, *sorted(tr.trace_signals(study, sc))]))
    settings = TransientSettings(
        factors=list(study.factors),
        bounds={n: (f.low, f.high) for n, f in study.factors.items()},
        scenario=sc,
        model_rate_hz=float(plant.model_rate_hz),
        limits=limit_specs(study.limits),
        channels=keep if study.bench.channels else (),
        max_retries=study.bench.max_retries,
    )
    record = CampaignRecord(
        name=study.study.name,
        sha256=study.source_hash or hashlib.sha256(b"").hexdigest(),
        factors=tuple(
            FactorRange(n, f.low, f.high, f.unit or None) for n, f in study.factors.items()
        ),
        text=study.source_text,
    )
    pspec = PlantSpec(
        model=study.study.model,
        address=study.bench.address,
        clock="lockstep",
        seed=study.study.seed,
        watchdog_ms=study.bench.watchdog_ms,
        serve_args=tuple(serve),
    )
    return TransientSpec(record, settings, pspec)


def _responses(study: tr.Study, sc: Any) -> Callable[[pd.DataFrame], dict[str, float]]:
    checks = tr.response_checks(study, sc)
    return lambda trace: tr.responses_from_trace(study, checks, trace)


def read_points(study: tr.Study, sc: Any, store: Path) -> pd.DataFrame:
    """Factors, responses (recomputed from the stored traces), ``stable``, ``status`` and
    ``point_id`` of every measured point of a store (infeasible / failed points left out)."""
    from bench.store import Store

    calc = _responses(study, sc)
    rows = []
    with Store.open(store, readonly=True) as st:
        for rec in st.points().to_dict("records"):
            if rec["status"] not in ("done", "unstable"):
                continue
            resp = calc(st.trace(int(rec["point_id"])))
            row = {n: float(rec[n]) for n in study.factors}
            row.update(resp)
            row["stable"] = all(math.isfinite(v) for v in resp.values())
            row.update(point_id=int(rec["point_id"]), status=rec["status"])
            rows.append(row)
    cols = [*study.factors, *study.responses, "stable", "point_id", "status"]
    return pd.DataFrame(rows, columns=cols)


# --- optimise: candidates confirmed on the bench ---------------------------------------------
def _confirm(
    study: tr.Study,
    sc: Any,
    spec: Any,
    root: Path,
    candidates: list[tuple[dict, dict]],
    bench: Any,
    progress: bool | None,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    from bench.transient import run_transient

    frame = pd.DataFrame([c for c, _ in candidates])
    digest = hashlib.sha256(frame.to_csv(index=False, float_format="%.17g").encode()).hexdigest()
    head = pd.DataFrame(
        {"point_id": range(len(frame)), "op_id": 0, "speed_rpm": 0.0, "torque_nm": 0.0}
    )
    side = root / f"confirm-{digest[:12]}.db"
    summary = run_transient(
        spec,
        pd.concat([head, frame], axis=1),
        side,
        _responses(study, sc),
        progress=progress,
        bench=bench,
    )
    measured = read_points(study, sc, side).set_index("point_id")
    tried = []
    for k, (setting, predicted) in enumerate(candidates):
        got = (
            {r: float(measured.at[k, r]) for r in study.responses}
            if k in measured.index
            else dict.fromkeys(study.responses, math.nan)
        )
        tried.append(
            {
                "setting": setting,
                "predicted": predicted,
                "measured": got,
                "meets": tr._meets(study, got),
            }
        )
    return tried, summary


def _optimise(
    study: tr.Study,
    sc: Any,
    spec: Any,
    root: Path,
    pts: pd.DataFrame,
    bench: Any,
    progress: bool | None,
) -> tuple[dict[str, Any], dict[str, dict[str, float]], Any]:
    from plant.fileio import atomic_write_text

    models, quality = tr._fit_all(study, pts)
    atomic_write_text(root / "points.csv", pts.to_csv(index=False, float_format="%.6g"))
    from calibrate.models.persist import save_model

    (root / "models").mkdir(exist_ok=True)
    for name, model in models.items():  # calibrate.models.persist.load_model reads them
        save_model(model, root / "models" / name)
    atomic_write_text(root / "models" / "quality.json", json.dumps(quality, indent=1))
    candidates = tr._choose(study, pts, models)
    tried, summary = _confirm(study, sc, spec, root, candidates, bench, progress)
    chosen = next((t for t in tried if t["meets"]), tried[-1])
    doc = {
        "campaign": study.study.name,
        "campaign_hash": study.source_hash,
        "minimise": study.optimisation.minimise,
        "best": chosen["setting"],
        "predicted": chosen["predicted"],
        "measured": chosen["measured"],
        "verified": chosen["meets"],
        "confirmation_runs": tried.index(chosen) + 1,
        "candidates": tried,
        "confirm_store": summary["store"],
    }
    (root / "result").mkdir(exist_ok=True)
    atomic_write_text(root / "result" / "result.json", json.dumps(doc, indent=1))
    return doc, quality, models


# --- validate: the exported labels on the plant ----------------------------------------------
def _calibrated_plant(study: tr.Study, label_file: Path) -> tuple[Any, str, dict[str, float]]:
    """The plant with its ECU loading ``label_file`` (``via = "ecu"``); a plant that takes no
    calibration file gets the labels' values as its inputs (``via = "inputs"``)."""
    from plant.ecu.formats import load_file
    from plant.family import get_plant

    try:
        return get_plant(study.study.model, calibration=label_file), "ecu", {}
    except TypeError as exc:
        if "calibration" not in str(exc):
            raise
    cal = load_file(label_file)
    setting = {n: float(cal.value(f.label)) for n, f in study.factors.items() if f.label}
    return get_plant(study.study.model), "inputs", setting


def validate_labels(study: tr.Study, sc: Any, label_file: Path) -> dict[str, Any]:
    """Run the manoeuvre on the plant with its ECU loading ``label_file`` and with the
    baseline calibration; figures of both, whether the bounds are met and whether the
    objective beats the baseline."""
    from plant.family import get_plant
    from plant.scenario import run_scenario

    checks = tr.response_checks(study, sc)
    out: dict[str, Any] = {"scenario": sc.name, "labels": str(label_file)}
    new, via, setting = _calibrated_plant(study, label_file)
    out["via"] = via
    for which, plant, initial in (
        ("baseline", get_plant(study.study.model), {}),
        ("new", new, setting),
    ):
        res = run_scenario(dataclasses.replace(sc, initial={**sc.initial, **initial}), plant)
        out[which] = {
            "responses": tr.responses_from_trace(study, checks, res.trace),
            "gains": plant.get(list(study.factors)),
            "checks_passed": res.passed,
        }
    obj = study.optimisation.minimise
    new, base = out["new"]["responses"], out["baseline"]["responses"]
    out["meets_bounds"] = tr._meets(study, new)
    out["baseline_meets_bounds"] = tr._meets(study, base)
    out["objective"] = obj
    out["better_than_baseline"] = bool(new[obj] < base[obj])
    return out


# --- the whole loop --------------------------------------------------------------------------
def run(
    study: tr.Study,
    root: str | Path,
    *,
    force: bool = False,
    address: str | None = None,
    limit_points: int | None = None,
    progress: bool | None = None,
    on_stage: Callable[[str], None] | None = None,
) -> TransientRunOutcome:
    """Plan, bench (resumed), and once every point is measured fit, optimise (confirmed on
    the bench), export and validate, into the run directory ``root``."""
    from bench.transient import TransientBench
    from calibrate.outputs import guard_run_directory
    from plant.family import get_plant
    from plant.fileio import atomic_write_text

    root = Path(root)
    say = on_stage or (lambda m: None)
    plant = get_plant(study.study.model)
    sc = tr._scenario(study, plant)  # bad input stops here, before anything is written
    spec = transient_spec(study, plant, sc)
    guard_run_directory(root, force=force)
    root.mkdir(parents=True, exist_ok=True)
    out = TransientRunOutcome(study, root)

    def timed(name: str, what: str, fn: Callable[[], Any]) -> Any:
        say(f"[{name}] {what}")
        t0 = time.perf_counter()
        res = fn()
        out.stages[name] = round(time.perf_counter() - t0, 2)
        return res

    plan = timed("plan", f"plan -> {root / 'plan.csv'}", lambda: _plan(study, root))
    out.n_points = len(plan)
    # one plant link for the bench and the confirmation runs (opened only when needed)
    with TransientBench(spec, address) as bench:
        ok = _bench_stages(study, sc, spec, root, plan, out, timed, bench, limit_points, progress)
    if not ok:
        return out
    out.label_file = timed(
        "export",
        f"export {study.export.format}",
        lambda: tr._export(study, out.result["best"], root),
    )
    if out.label_file is None:
        raise ConfigError("no factor has a label: nothing to export", key="factors")
    out.validation = timed(
        "validate",
        f"validate the labels on {study.study.model} -> {root / 'validation.json'}",
        lambda: validate_labels(study, sc, out.label_file),
    )
    atomic_write_text(root / "validation.json", json.dumps(out.validation, indent=1))
    return out


def _bench_stages(
    study: tr.Study,
    sc: Any,
    spec: Any,
    root: Path,
    plan: pd.DataFrame,
    out: TransientRunOutcome,
    timed: Callable[[str, str, Callable[[], Any]], Any],
    bench: Any,
    limit_points: int | None,
    progress: bool | None,
) -> bool:
    """bench, fit and optimise (confirmation on the bench) of :func:`run`; False when the
    bench stopped before the plan was done."""
    from bench.transient import run_transient

    store = root / "store.db"
    try:
        out.bench = timed(
            "bench",
            f"bench {study.study.scenario} on {bench.address} -> {store}",
            lambda: run_transient(
                spec,
                plan,
                store,
                _responses(study, sc),
                limit_points=limit_points,
                progress=progress,
                bench=bench,
            ),
        )
    except StoreError as exc:
        raise ConfigError(f"{exc} (the run directory belongs to another campaign)") from exc
    if not out.bench["complete"]:
        return False
    pts = timed("fit", f"fit -> {root / 'models'}", lambda: read_points(study, sc, store))
    if int(pts["stable"].sum()) < 3:
        raise ConfigError(
            f"only {int(pts['stable'].sum())} of {len(plan)} points gave every response; "
            "widen the factor ranges or check the response definitions",
            key="responses",
        )
    out.result, out.quality, _ = timed(
        "optimise",
        f"optimise, confirm on the bench -> {root / 'result'}",
        lambda: _optimise(study, sc, spec, root, pts, bench, progress),
    )
    return True
