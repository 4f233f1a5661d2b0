"""Glue from measured data (the store's measurements frame) to fitted response models.

:func:`fit_responses` takes the frame of :meth:`bench.store.Store.measurements` (or any frame
with the same columns: ``point_id``, ``op_id``, ``status``, ``speed_rpm``, ``torque_nm``, one
column per factor, one per response) and returns a :class:`FittedSet`: one model per response
(global scope: operating variables as inputs) or per response and operating point (local
scope), the model type chosen per response by cross-validated error when ``type = "auto"``,
the quality figures, a convex hull per operating point and, when the store holds both
feasible and infeasible points, a feasibility classifier (trained on the measured points as
feasible, the infeasible / unstable targets as infeasible and their last safe settings,
``boundary_<factor>``, as feasible).

:func:`load_store` reads a store file into what :func:`fit_responses` needs.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from calibrate.jsonio import dumps, to_jsonable
from calibrate.models.base import Surrogate
from calibrate.models.boundary import FeasibilityClassifier, OperatingPointHulls
from calibrate.models.persist import (
    atomic_write_npz,
    atomic_write_text,
    load_model,
    save_model,
)
from calibrate.models.quality import (
    Quality,
    assess,
    find_outliers,
    r2,
    refit_without_outliers,
    rmse,
)
from calibrate.models.selection import AUTO_ORDER, choose_kind, fit_candidates
from calibrate.parallel import run_tasks
from plant import fileio
from plant.errors import ConfigError, FormatError, ModelError

log = logging.getLogger(__name__)

OPVARS = ("speed_rpm", "torque_nm")
FORMAT = "hil-calibrate.fitted-set"
VERSION = 1
INFEASIBLE = ("infeasible", "unstable")


@dataclass
class FitSettings:
    """Model settings (the ``[model]`` section, or given directly).

    Attributes
    ----------
    type : {"auto", "gp", "poly", "rbf"}
    scope : {"local", "global"}
    cv_folds : int
        Folds of the k-fold CV quality figure (``kfold``) and of ``criterion = "kfold"``.
    exclude_outliers : bool
        Refit without points whose LOO residual exceeds 3.5 x the LOO RMSE.
    options : dict
        Per model type constructor settings (``{"poly": {"order": 3}}``); ``criterion``
        (``"loo"`` default, or ``"kfold"``), ``candidates`` (list of types for ``auto``),
        ``kfold`` (bool, compute the k-fold CV figure, default True) and ``feasibility``
        (``"gpc"`` / ``"svc"`` / ``"none"``) are read from here too.
    """

    type: str = "auto"
    scope: str = "global"
    cv_folds: int = 5
    exclude_outliers: bool = False
    options: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_section(cls, section: Any) -> FitSettings:
        """From a :class:`calibrate.campaign.ModelSection` (or a mapping)."""
        if section is None:
            return cls()
        if isinstance(section, FitSettings):
            return section
        get = (
            section.get
            if isinstance(section, Mapping)
            else (lambda k, d=None: getattr(section, k, d))
        )
        return cls(
            type=get("type", "auto"),
            scope=get("scope", "global"),
            cv_folds=int(get("cv_folds", 5)),
            exclude_outliers=bool(get("exclude_outliers", False)),
            options=dict(get("options", {}) or {}),
        )


@dataclass
class ResponseFit:
    """The fitted model(s) of one response.

    Attributes
    ----------
    name : str
    kind : str
        Model type used (``gp``, ``poly``, ``rbf``).
    scope : str
    inputs : list of str
        Model inputs (``speed_rpm``, ``torque_nm`` first for global models, then factors).
    transform : str
    models : dict
        ``{"global": model}`` or ``{op_id: model}``.
    quality : Quality
        Pooled over all points (local models: LOO residuals of each op's model).
    scores : dict
        CV RMSE per candidate type (automatic choice), or the reason it was skipped.
    """

    name: str
    kind: str
    scope: str
    inputs: list[str]
    transform: str
    models: dict[Any, Surrogate]
    quality: Quality
    scores: dict[str, Any] = field(default_factory=dict)


def _safe(name: Any) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", str(name))


class FittedSet:
    """All fitted response models of a campaign, with boundaries and operating points.

    Attributes
    ----------
    factors : list of str
    responses : dict of ResponseFit
    operating_points : DataFrame
        ``op_id``, ``speed_rpm``, ``torque_nm``, ``weight``.
    factor_bounds : dict
        ``{factor: (low, high)}``.
    hulls : OperatingPointHulls or None
    feasibility : FeasibilityClassifier or None
    meta : dict
        Free provenance (campaign name and hash).
    """

    def __init__(
        self,
        factors: Sequence[str],
        responses: Mapping[str, ResponseFit],
        operating_points: pd.DataFrame,
        factor_bounds: Mapping[str, tuple[float, float]],
        hulls: OperatingPointHulls | None = None,
        feasibility: FeasibilityClassifier | None = None,
        meta: Mapping[str, Any] | None = None,
    ) -> None:
        self.factors = list(factors)
        self.responses = dict(responses)
        self.operating_points = operating_points.reset_index(drop=True)
        self.factor_bounds = {k: (float(v[0]), float(v[1])) for k, v in factor_bounds.items()}
        self.hulls = hulls
        self.feasibility = feasibility
        self.meta = dict(meta or {})

    # --- prediction ----------------------------------------------------------------------
    def _op_row(self, op_id: Any) -> pd.Series:
        rows = self.operating_points[self.operating_points["op_id"] == op_id]
        if rows.empty:
            raise ModelError(
                f"unknown operating point {op_id!r}; known: "
                f"{', '.join(map(str, self.operating_points['op_id']))}"
            )
        return rows.iloc[0]

    def predict(self, frame: pd.DataFrame, responses: Sequence[str] | None = None) -> pd.DataFrame:
        """Predict responses (mean ``S`` and standard deviation ``S_sd``) for a frame.

        ``frame`` needs the factor columns and ``speed_rpm``/``torque_nm`` (global models) or
        ``op_id`` (local models).
        """
        out = pd.DataFrame(index=frame.index)
        for name in responses or list(self.responses):
            fit = self.responses.get(name)
            if fit is None:
                raise ModelError(
                    f"no model for response {name!r}; fitted: {', '.join(self.responses)}"
                )
            mean = np.empty(len(frame))
            sd = np.empty(len(frame))
            if fit.scope == "global":
                m, s = fit.models["global"].predict(frame[fit.inputs], return_std=True)
                mean[:], sd[:] = m, s
            else:
                if "op_id" not in frame.columns:
                    raise ModelError("local models need an op_id column to predict")
                ops = frame["op_id"].to_numpy()
                for op in pd.unique(ops):
                    if op not in fit.models:
                        raise ModelError(f"{name}: no local model for operating point {op!r}")
                    rows = np.flatnonzero(ops == op)
                    m, s = fit.models[op].predict(frame.iloc[rows][fit.inputs], return_std=True)
                    mean[rows], sd[rows] = m, s
            out[name] = mean
            out[f"{name}_sd"] = sd
        return out

    def point_predictor(self, op_id: Any, responses: Sequence[str] | None = None):
        """``predict(X) -> {response: (mean, sd)}`` at operating point ``op_id`` (X: factors)."""
        row = self._op_row(op_id)
        names = list(responses or self.responses)
        for n in names:
            if n not in self.responses:
                raise ModelError(
                    f"no model for response {n!r}; fitted: {', '.join(self.responses)}"
                )
        speed, torque = float(row["speed_rpm"]), float(row["torque_nm"])
        d = len(self.factors)

        def predict(X: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
            X = np.asarray(X, dtype=float).reshape(-1, d)
            full = np.column_stack([np.full(len(X), speed), np.full(len(X), torque), X])
            out = {}
            for n in names:
                fit = self.responses[n]
                if fit.scope == "global":
                    out[n] = fit.models["global"].predict(full, return_std=True)
                else:
                    out[n] = fit.models[op_id].predict(X, return_std=True)
            return out

        return predict

    def quality_table(self) -> list[dict[str, Any]]:
        """One row per response: model, transform, scope, quality figures, candidate scores."""
        rows = []
        for name, fit in self.responses.items():
            row = {
                "response": name,
                "model": fit.kind,
                "scope": fit.scope,
                "transform": fit.transform,
                **fit.quality.as_dict(),
                "scores": {
                    k: (v if isinstance(v, str) else float(v)) for k, v in fit.scores.items()
                },
            }
            rows.append(row)
        return rows

    # --- persistence ----------------------------------------------------------------------
    def save(self, directory: str | Path) -> Path:
        """Save everything under ``directory`` (replaced atomically: temp dir, then rename)."""
        target = Path(directory)
        with fileio.atomic_directory(target) as tmp:
            self._write(tmp)
        return target

    def _write(self, d: Path) -> None:
        manifest: dict[str, Any] = {
            "format": FORMAT,
            "version": VERSION,
            "factors": self.factors,
            "factor_bounds": {k: list(v) for k, v in self.factor_bounds.items()},
            "operating_points": json.loads(self.operating_points.to_json(orient="records")),
            "meta": self.meta,
            "responses": {},
        }
        for name, fit in self.responses.items():
            files = {}
            for key, model in fit.models.items():
                stem = f"{_safe(name)}__{_safe(key)}"
                save_model(model, d / stem)
                files[str(key)] = stem
            manifest["responses"][name] = {
                "kind": fit.kind,
                "scope": fit.scope,
                "inputs": fit.inputs,
                "transform": fit.transform,
                "models": files,
                "model_keys": [k if isinstance(k, str) else int(k) for k in fit.models],
                "quality": fit.quality.as_dict(),
                "scores": {
                    k: (v if isinstance(v, str) else float(v)) for k, v in fit.scores.items()
                },
            }
        if self.hulls is not None:
            arrays = {f"op_{i}": h.points_ for i, h in enumerate(self.hulls.hulls_.values())}
            atomic_write_npz(d / "hulls.npz", arrays)
            manifest["hulls"] = {
                "factors": self.hulls.factors,
                "bounds": self.hulls.bounds,
                "tolerance": self.hulls.tolerance,
                "op_ids": to_jsonable(list(self.hulls.hulls_)),
                "op_xy": self.hulls.op_xy_.tolist(),
            }
        if self.feasibility is not None:
            meta, arrays = self.feasibility.get_state()
            atomic_write_npz(d / "feasibility.npz", arrays)
            manifest["feasibility"] = meta
        atomic_write_text(d / "manifest.json", dumps(manifest, indent=1))

    @classmethod
    def load(cls, directory: str | Path) -> FittedSet:
        """Load a set saved by :meth:`save`."""
        d = Path(directory)
        mpath = d / "manifest.json"
        if not mpath.is_file():
            raise FormatError("no manifest.json: not a fitted-model directory", path=str(d))
        try:
            man = json.loads(mpath.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise FormatError(f"not valid JSON: {exc}", path=str(mpath)) from None
        if man.get("format") != FORMAT or int(man.get("version", 0)) > VERSION:
            raise FormatError(
                f"not a fitted-model set of a supported version "
                f"({man.get('format')!r} v{man.get('version')})",
                path=str(mpath),
            )
        responses = {}
        for name, r in man["responses"].items():
            models = {}
            for key, (skey, stem) in zip(r["model_keys"], r["models"].items(), strict=True):
                if str(key) != skey:
                    raise FormatError(f"model keys of {name!r} are inconsistent", path=str(mpath))
                models[key] = load_model(d / stem)
            q = r["quality"]
            qual = Quality(
                **{
                    k: (
                        float("nan")
                        if v is None and k in ("rmse", "r2", "loo_rmse", "loo_r2")
                        else v
                    )
                    for k, v in q.items()
                }
            )
            responses[name] = ResponseFit(
                name=name,
                kind=r["kind"],
                scope=r["scope"],
                inputs=list(r["inputs"]),
                transform=r["transform"],
                models=models,
                quality=qual,
                scores=r["scores"],
            )
        ops = pd.DataFrame(man["operating_points"])
        hulls = None
        if "hulls" in man:
            h = man["hulls"]
            with np.load(d / "hulls.npz", allow_pickle=False) as z:
                pts = [z[f"op_{i}"] for i in range(len(h["op_ids"]))]
            frames = []
            for op, (sx, ty), P in zip(h["op_ids"], h["op_xy"], pts, strict=True):
                f = pd.DataFrame(P, columns=h["factors"])
                f["op_id"], f["speed_rpm"], f["torque_nm"] = op, sx, ty
                frames.append(f)
            hulls = OperatingPointHulls(h["factors"], h["bounds"], h["tolerance"]).fit(
                pd.concat(frames, ignore_index=True)
            )
        feas = None
        if "feasibility" in man:
            with np.load(d / "feasibility.npz", allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            feas = FeasibilityClassifier.from_state(man["feasibility"], arrays)
        return cls(
            man["factors"],
            responses,
            ops,
            {k: tuple(v) for k, v in man["factor_bounds"].items()},
            hulls,
            feas,
            man.get("meta"),
        )


def check_frame(
    frame: pd.DataFrame, factors: Sequence[str], responses: Sequence[str]
) -> pd.DataFrame:
    """Validate a measurements frame and return its measured (``done``) rows.

    Raises
    ------
    ModelError
        A missing column (a response absent from the store is named with the signals that
        are there), or NaN / infinite values in the measured rows (with the point ids).
    """
    need = ["op_id", *OPVARS, *factors]
    missing = [c for c in need if c not in frame.columns]
    if missing:
        raise ModelError(f"the data lack column(s): {', '.join(missing)}")
    absent = [r for r in responses if r not in frame.columns]
    if absent:
        have = sorted(c for c in frame.columns if f"{c}_sd" in frame.columns)
        raise ModelError(
            f"response(s) {', '.join(absent)} not in the measured data; "
            f"measured signals: {', '.join(have) or 'none'}"
        )
    done = frame[frame["status"] == "done"] if "status" in frame.columns else frame
    if done.empty:
        raise ModelError("no measured (status 'done') points in the data")
    cols = [*OPVARS, *factors, *responses]
    vals = done[cols].to_numpy(dtype=float)
    bad = ~np.isfinite(vals).all(axis=1)
    if bad.any():
        ids = (
            done["point_id"].to_numpy()[bad] if "point_id" in done.columns else np.flatnonzero(bad)
        )
        which = sorted(
            {c for c, col in zip(cols, (~np.isfinite(vals[bad])).any(axis=0), strict=True) if col}
        )
        raise ModelError(
            f"NaN or infinite values in {int(bad.sum())} measured point(s) "
            f"(point ids {', '.join(str(i) for i in ids[:20])}) in "
            f"{', '.join(which)}"
        )
    out = done.copy()
    if "point_id" in out.columns:
        out.index = pd.Index(out["point_id"].to_numpy(), name="point_id")
    return out


@dataclass
class _Groups:
    """The data of a fit split into the groups of one model each (one, or one per op)."""

    inputs: list[str]
    bounds: list[list[float]]
    frames: dict[Any, pd.DataFrame]

    def of(self, response: str) -> dict[Any, tuple[pd.DataFrame, np.ndarray]]:
        return {k: (g[self.inputs], g[response].to_numpy(float)) for k, g in self.frames.items()}

    def describe(self, key: Any) -> str:
        g = self.frames[key]
        return (
            f"operating point {key} ({g['speed_rpm'].mean():.0f} rpm, "
            f"{g['torque_nm'].mean():.0f} Nm, {len(g)} measured points)"
        )


def _groups(data: pd.DataFrame, factors: list[str], fbounds: list[list[float]], scope: str):
    if scope == "global":
        gb = [[float(data[v].min()), float(data[v].max())] for v in OPVARS] + fbounds
        return _Groups([*OPVARS, *factors], gb, {"global": data})
    return _Groups(list(factors), fbounds, {op: g for op, g in data.groupby("op_id", sort=True)})


def _candidates_task(
    X: pd.DataFrame, y: np.ndarray, kinds: list[str], tr: str, st: FitSettings, seed: int, bounds
) -> dict[str, Any]:
    """Task: every candidate type fitted to one (response, group)'s data."""
    return fit_candidates(
        X,
        y,
        kinds=kinds,
        transform=tr,
        options=st.options,
        criterion=st.options.get("criterion", "loo"),
        folds=st.cv_folds,
        seed=seed,
        bounds=bounds,
    )


def _finish_task(
    model: Surrogate,
    g: pd.DataFrame,
    inputs: list[str],
    name: str,
    st: FitSettings,
    seed: int,
    do_kfold: bool,
) -> tuple[Surrogate, list[Any], np.ndarray, Quality]:
    """Task: the chosen model of one (response, group): refitted without its outliers when
    asked, and its quality figures. Returns (model, excluded, labels kept, quality)."""
    excluded: list[Any] = []
    if st.exclude_outliers:
        model, excluded = refit_without_outliers(
            model, g[inputs], g[name].to_numpy(float), labels=g.index.to_numpy()
        )
    ex = set(excluded)
    labels = np.asarray([i for i in g.index if i not in ex])
    sub = g.loc[labels]
    X, y = sub[inputs], sub[name].to_numpy(float)
    folds = st.cv_folds if do_kfold and model.y_train_.size >= st.cv_folds else None
    try:
        part = assess(model, X, y, labels=labels, folds=folds, seed=seed)
    except ModelError as exc:
        if folds is None:
            raise
        # the k-fold training subsets are smaller than the model needs (the LOO figures,
        # which use every point but one, are still exact): no k-fold figure here
        log.info("%s: no k-fold CV (%s)", name, exc)
        part = assess(model, X, y, labels=labels, folds=None, seed=seed)
    return model, excluded, labels, part


def _fit_all(
    groups: _Groups,
    responses: list[str],
    st: FitSettings,
    transforms: Mapping[str, str],
    seed: int,
    do_kfold: bool,
) -> dict[str, ResponseFit]:
    """Choose and fit the model(s) of every response (one engine: :func:`choose_kind` over
    :func:`fit_candidates`). The (response x group) fits, then the chosen models' quality
    figures, are tasks (:func:`calibrate.parallel.run_tasks`: on the run's cluster if it has
    one, else here in order); choosing a type and pooling the figures happen here."""
    kinds = list(st.options.get("candidates", AUTO_ORDER)) if st.type == "auto" else [st.type]
    keys, inputs, local = list(groups.frames), groups.inputs, st.scope == "local"
    trs = {n: transforms.get(n, "none") for n in responses}
    cands = run_tasks(
        _candidates_task,
        [
            (g[inputs], g[n].to_numpy(float), kinds, trs[n], st, seed, groups.bounds)
            for n in responses
            for g in groups.frames.values()
        ],
    )
    sels = {}
    for i, name in enumerate(responses):
        fits = dict(zip(keys, cands[i * len(keys) : (i + 1) * len(keys)], strict=True))
        try:
            sels[name] = choose_kind(fits, kinds, groups.describe if local else None)
        except ModelError as exc:
            hint = (
                " (measure more points there, narrow its factor ranges, or use [model] "
                'scope = "global")'
                if local
                else ""
            )
            raise ModelError(f"{name}: {exc}{hint}") from None
    done = run_tasks(
        _finish_task,
        [
            (sels[n].models[k], groups.frames[k][[*inputs, n]], inputs, n, st, seed, do_kfold)
            for n in responses
            for k in keys
        ],
    )
    out = {}
    for i, name in enumerate(responses):
        parts = dict(zip(keys, done[i * len(keys) : (i + 1) * len(keys)], strict=True))
        quality = _pool_quality(parts)
        quality.excluded = [e for p in parts.values() for e in p[1]]
        log.info("%s: %s model, LOO RMSE %.4g", name, sels[name].kind, quality.loo_rmse)
        out[name] = ResponseFit(
            name=name,
            kind=sels[name].kind,
            scope=st.scope,
            inputs=inputs,
            transform=trs[name],
            models={k: p[0] for k, p in parts.items()},
            quality=quality,
            scores=sels[name].scores,
        )
    return out


def _feasibility(
    frame: pd.DataFrame, factors: list[str], method: str, seed: int
) -> FeasibilityClassifier | None:
    """The feasibility classifier: measured points and the last safe settings on the way to
    an infeasible point are feasible, the infeasible / unstable targets are not."""
    if method == "none" or "status" not in frame.columns:
        return None
    cols = [*OPVARS, *factors]
    sub = frame[frame["status"].isin(("done", *INFEASIBLE))]
    sub = sub[np.isfinite(sub[cols].to_numpy(dtype=float)).all(axis=1)]
    X = sub[cols]
    lab = (sub["status"] == "done").to_numpy()
    bcols = [f"boundary_{f}" for f in factors]
    if all(c in frame.columns for c in bcols):
        bad = frame[frame["status"].isin(INFEASIBLE)]
        safe = bad[[*OPVARS, *bcols]].rename(columns=dict(zip(bcols, factors, strict=True)))
        safe = safe[np.isfinite(safe.to_numpy(dtype=float)).all(axis=1)]
        if not safe.empty:
            X = pd.concat([X, safe[cols]], ignore_index=True)
            lab = np.r_[lab, np.ones(len(safe), dtype=bool)]
    if lab.any() and (~lab).sum() >= 2:
        return FeasibilityClassifier(method=method, random_state=seed).fit(X, lab)
    return None


def fit_responses(
    frame: pd.DataFrame,
    factors: Sequence[str],
    responses: Sequence[str],
    settings: Any = None,
    *,
    transforms: Mapping[str, str] | None = None,
    operating_points: pd.DataFrame | None = None,
    factor_bounds: Mapping[str, tuple[float, float]] | None = None,
    seed: int = 0,
    kfold: bool | None = None,
    meta: Mapping[str, Any] | None = None,
) -> FittedSet:
    """Fit one model per response (and per operating point for local scope).

    Parameters
    ----------
    frame : DataFrame
        Measurements (see the module notes); rows with status other than ``done`` train only
        the feasibility classifier.
    factors, responses : sequence of str
        Factor and response column names.
    settings : ModelSection, FitSettings or mapping, optional
        Model type, scope, CV folds, outlier exclusion, options.
    transforms : mapping, optional
        Output transform per response (``none``, ``log``, ``boxcox``).
    operating_points : DataFrame, optional
        ``op_id, speed_rpm, torque_nm, weight`` (default: from the frame, weight 1).
    factor_bounds : mapping, optional
        ``{factor: (low, high)}`` (default: the data range); used for input scaling.
    kfold : bool, optional
        Compute the k-fold CV figure (default ``options["kfold"]``, else True).

    Raises
    ------
    ModelError
        Missing response, NaN (with point ids), too few points (saying how many are needed).
    """
    st = FitSettings.from_section(settings)
    if st.scope not in ("local", "global"):
        raise ConfigError(f"model.scope must be 'local' or 'global', got {st.scope!r}")
    criterion = st.options.get("criterion", "loo")
    if criterion not in ("loo", "kfold"):
        raise ConfigError(f"model.options.criterion must be 'loo' or 'kfold', got {criterion!r}")
    transforms = dict(transforms or {})
    factors = list(factors)
    responses = list(responses)
    if not responses:
        raise ConfigError("no responses to fit")
    data = check_frame(frame, factors, responses)
    if factor_bounds is None:
        factor_bounds = {f: (float(data[f].min()), float(data[f].max())) for f in factors}
    fb = {f: (float(factor_bounds[f][0]), float(factor_bounds[f][1])) for f in factors}
    if operating_points is None:
        operating_points = (
            data.groupby("op_id", sort=True)[list(OPVARS)].mean().reset_index().assign(weight=1.0)
        )
    ops = operating_points.copy()
    if "weight" not in ops.columns:
        ops["weight"] = 1.0
    do_kfold = bool(st.options.get("kfold", True)) if kfold is None else bool(kfold)
    fbounds = [list(fb[f]) for f in factors]
    groups = _groups(data, factors, fbounds, st.scope)
    fitted = _fit_all(groups, responses, st, transforms, seed, do_kfold)
    hulls = None
    try:
        hulls = OperatingPointHulls(factors, fbounds).fit(data)
    except ModelError as exc:
        log.warning("no convex-hull boundary: %s", exc)
    feas = _feasibility(frame, factors, st.options.get("feasibility", "gpc"), seed)
    return FittedSet(
        factors, fitted, ops[["op_id", "speed_rpm", "torque_nm", "weight"]], fb, hulls, feas, meta
    )


def _pool_quality(parts: Mapping[Any, tuple[Surrogate, list[Any], np.ndarray, Quality]]) -> Quality:
    """Quality figures of one response pooled over its models (one per op for local) from
    each model's :func:`_finish_task`."""
    if len(parts) == 1:
        return next(iter(parts.values()))[3]
    models = [p[0] for p in parts.values()]
    y = np.concatenate([m.y_train_ for m in models])
    fit = np.concatenate([m.predict(m.X_train_) for m in models])
    loo = np.concatenate([m.loo_predict() for m in models])
    q = Quality(
        n=int(y.size), rmse=rmse(y, fit), r2=r2(y, fit), loo_rmse=rmse(y, loo), loo_r2=r2(y, loo)
    )
    lab = np.concatenate([p[2] for p in parts.values()])
    idx = find_outliers(y - loo, q.loo_rmse)
    q.outliers = [v.item() if isinstance(v, np.generic) else v for v in lab[idx]]
    q.outlier_residuals = [float(v) for v in (y - loo)[idx]]
    cvs = [(p[3].cv_rmse, p[3].n) for p in parts.values() if p[3].cv_rmse is not None]
    if cvs:
        q.cv_rmse = float(np.sqrt(sum(c**2 * n for c, n in cvs) / sum(n for _, n in cvs)))
    return q


def open_store(path: str | Path) -> Any:
    """Open a bench store read-only; a missing file or one that is not a store is bad input
    (``ConfigError`` naming it), not a failure of the run."""
    from bench.store import Store
    from plant.errors import StoreError

    p = Path(path)
    if not p.exists():
        raise ConfigError(f"store {str(p)!r} does not exist", key="store")
    if not p.is_file():
        raise ConfigError(f"store {str(p)!r} is not a file", key="store")
    try:
        return Store.open(p, readonly=True)
    except StoreError as exc:
        raise ConfigError(str(exc), key="store") from None


@dataclass
class StoreData:
    """What :func:`load_store` reads: measurements, operating points, campaign text, meta."""

    measurements: pd.DataFrame
    operating_points: pd.DataFrame
    campaign_text: str
    meta: dict[str, Any]


def load_store(path: str | Path) -> StoreData:
    """Read a bench store (read-only) into a :class:`StoreData`.

    Raises
    ------
    ConfigError
        When the file does not exist or is not a bench store.
    """
    store = open_store(path)
    try:
        return StoreData(
            store.measurements(), store.operating_points(), store.campaign_text(), store.meta()
        )
    finally:
        store.close()
