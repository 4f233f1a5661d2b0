"""Model construction by name and automatic choice per response by cross-validated error."""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calibrate.models.base import Surrogate, as_matrix, as_vector
from calibrate.models.gp import GaussianProcessSurrogate
from calibrate.models.poly import PolynomialSurrogate
from calibrate.models.quality import kfold_predict
from calibrate.models.rbf import RBFSurrogate
from plant.errors import ModelError

log = logging.getLogger(__name__)

MODEL_CLASSES: dict[str, type[Surrogate]] = {
    "gp": GaussianProcessSurrogate,
    "poly": PolynomialSurrogate,
    "rbf": RBFSurrogate,
}
AUTO_ORDER: tuple[str, ...] = ("gp", "poly", "rbf")


def make_model(
    kind: str,
    *,
    transform: str = "none",
    options: Mapping[str, Any] | None = None,
    seed: int = 0,
    bounds: Sequence[Sequence[float]] | None = None,
) -> Surrogate:
    """Build an unfitted surrogate called ``kind`` (``gp``, ``poly``, ``rbf``).

    ``options`` are constructor settings of that class (e.g. ``{"order": 3}`` for ``poly``);
    an unknown option is refused with the valid ones.
    """
    try:
        cls = MODEL_CLASSES[kind]
    except KeyError:
        raise ModelError(
            f"unknown model type {kind!r}; valid: {', '.join(MODEL_CLASSES)}"
        ) from None
    opts = dict(options or {})
    valid = set(cls().get_params())
    bad = sorted(set(opts) - valid)
    if bad:
        raise ModelError(
            f"model.options.{kind}: unknown setting(s) {', '.join(bad)}; "
            f"valid: {', '.join(sorted(valid))}"
        )
    if "random_state" in valid:
        opts.setdefault("random_state", seed)
    return cls(
        transform=transform,
        bounds=bounds,
        **{k: v for k, v in opts.items() if k not in ("transform", "bounds")},
    )


@dataclass
class Selection:
    """What :func:`select_models` chose.

    Attributes
    ----------
    kind : str
        The model type with the lowest cross-validated RMSE.
    models : dict
        The chosen type fitted to each group (``{key: model}``).
    score : float
        Its CV RMSE, pooled over the groups (response units).
    scores : dict
        CV RMSE per candidate type, or why it could not be used.
    """

    kind: str
    models: dict[Any, Surrogate]
    score: float
    scores: dict[str, float | str] = field(default_factory=dict)


@dataclass
class Unusable:
    """Why a candidate type could not be fitted to a group (``of_group`` False: the type or
    its settings are wrong, whatever the data)."""

    reason: str
    of_group: bool = True


def _cv_residuals(model: Surrogate, X: Any, y: np.ndarray, criterion: str, folds: int, seed: int):
    if criterion == "loo":
        return model.loo_residuals()
    return y - kfold_predict(model, X, y, folds, seed)


def select_models(
    groups: Mapping[Any, tuple[Any, Any]],
    *,
    kinds: Sequence[str] = AUTO_ORDER,
    transform: str = "none",
    options: Mapping[str, Mapping[str, Any]] | None = None,
    criterion: str = "loo",
    folds: int = 5,
    seed: int = 0,
    bounds: Sequence[Sequence[float]] | None = None,
    describe: Callable[[Any], str] | None = None,
) -> Selection:
    """Fit each candidate type to every group; keep the type with the lowest pooled CV RMSE.

    The one model-selection engine of calibrate: one group for a global model (or a single
    data set), one group per operating point for local models, where a type is usable only if
    it fits every group and its score pools the cross-validation residuals of all groups.

    Parameters
    ----------
    groups : mapping
        ``{key: (X, y)}``: the data of each model of a candidate.
    kinds : sequence of str
        Candidate model types, in order of preference at equal scores.
    options : mapping, optional
        Constructor settings per type (``{"poly": {"order": 3}}``).
    criterion : {"loo", "kfold"}
        ``loo``: leave-one-out RMSE (closed form for every model, hyperparameters fixed);
        ``kfold``: ``folds``-fold CV RMSE (refits each model ``folds`` times).
    bounds : sequence, optional
        Input scaling ranges, one ``[low, high]`` per input.
    describe : callable, optional
        ``describe(key)``: how a failing group is named in the reason (e.g. the operating
        point); default: not named (single group).

    Raises
    ------
    ModelError
        No candidate can be fitted: every reason, e.g. too few points saying how many the
        candidate needs.
    """
    if criterion not in ("loo", "kfold"):
        raise ModelError(f"selection criterion must be 'loo' or 'kfold', got {criterion!r}")
    fits = {
        key: fit_candidates(
            X,
            y,
            kinds=kinds,
            transform=transform,
            options=options,
            criterion=criterion,
            folds=folds,
            seed=seed,
            bounds=bounds,
        )
        for key, (X, y) in groups.items()
    }
    return choose_kind(fits, kinds, describe)


def fit_candidates(
    X: Any,
    y: Any,
    *,
    kinds: Sequence[str] = AUTO_ORDER,
    transform: str = "none",
    options: Mapping[str, Mapping[str, Any]] | None = None,
    criterion: str = "loo",
    folds: int = 5,
    seed: int = 0,
    bounds: Sequence[Sequence[float]] | None = None,
) -> dict[str, tuple[Surrogate, np.ndarray] | Unusable]:
    """Fit every candidate type to one group's data: ``{kind: (model, CV residuals)}``, or
    ``{kind: Unusable(reason)}`` when it cannot be fitted there: the part of
    :func:`select_models` that depends on one group only, so the groups can be fitted
    anywhere, in any order."""
    options = options or {}
    out: dict[str, tuple[Surrogate, np.ndarray] | Unusable] = {}
    for kind in kinds:
        try:
            model = make_model(
                kind, transform=transform, options=options.get(kind), seed=seed, bounds=bounds
            )
        except ModelError as exc:  # the type or its settings, not this group's data
            out[kind] = Unusable(str(exc), of_group=False)
            continue
        try:
            model.fit(X, y)
            res = _cv_residuals(model, X, np.asarray(y, float), criterion, folds, seed)
        except ModelError as exc:
            out[kind] = Unusable(str(exc))
            continue
        out[kind] = (model, res)
    return out


def choose_kind(
    fits: Mapping[Any, Mapping[str, tuple[Surrogate, np.ndarray] | Unusable]],
    kinds: Sequence[str] = AUTO_ORDER,
    describe: Callable[[Any], str] | None = None,
) -> Selection:
    """The type with the lowest CV RMSE pooled over the groups' :func:`fit_candidates`; a type
    is usable only if it fitted every group (the first failing group, in order, is named)."""
    scores: dict[str, float | str] = {}
    reasons: list[str] = []
    best: Selection | None = None
    for kind in kinds:
        failed = next(
            ((k, f[kind]) for k, f in fits.items() if isinstance(f[kind], Unusable)), None
        )
        if failed is not None:
            key, bad = failed
            why = bad.reason
            if describe is not None and bad.of_group:
                why = f"{describe(key)}: {why}"
            scores[kind] = f"not usable: {why}"
            reasons.append(why)
            continue
        models = {k: f[kind][0] for k, f in fits.items()}
        res = np.concatenate([f[kind][1] for f in fits.values()])
        score = float(np.sqrt(np.mean(res**2)))
        if not np.isfinite(score):
            scores[kind] = "not usable: non-finite CV error"
            reasons.append(f"{kind}: non-finite CV error")
            continue
        scores[kind] = score
        if best is None or score < best.score:
            best = Selection(kind, models, score)
    if best is None:
        raise ModelError(f"no model could be fitted: {'; '.join(reasons)}")
    best.scores = scores
    log.debug("model choice %s", scores)
    return best


def select_model(
    X: Any,
    y: Any,
    *,
    kinds: Sequence[str] = AUTO_ORDER,
    transform: str = "none",
    options: Mapping[str, Mapping[str, Any]] | None = None,
    criterion: str = "loo",
    folds: int = 5,
    seed: int = 0,
    bounds: Sequence[Sequence[float]] | None = None,
) -> tuple[Surrogate, dict[str, float | str]]:
    """One data set: the model type with the lowest CV RMSE, fitted on all the data, and the
    score of every candidate (:func:`select_models` with one group)."""
    A, _, labels = as_matrix(X)
    v = as_vector(y, A.shape[0], labels)
    sel = select_models(
        {"all": (X, v)},
        kinds=kinds,
        transform=transform,
        options=options,
        criterion=criterion,
        folds=folds,
        seed=seed,
        bounds=bounds,
    )
    return sel.models["all"], sel.scores
