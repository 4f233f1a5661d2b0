"""Model construction by name and automatic choice per response by cross-validated error."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from calibrate.models.base import Surrogate, as_matrix, as_vector
from calibrate.models.gp import GaussianProcessSurrogate
from calibrate.models.poly import PolynomialSurrogate
from calibrate.models.quality import kfold_predict, rmse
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
    """Fit each candidate model and keep the one with the lowest cross-validated RMSE.

    Parameters
    ----------
    kinds : sequence of str
        Candidate model types.
    criterion : {"loo", "kfold"}
        ``loo``: leave-one-out RMSE (closed form for every model, hyperparameters fixed);
        ``kfold``: ``folds``-fold CV RMSE (refits each model ``folds`` times).

    Returns
    -------
    model : Surrogate
        The chosen model, fitted on all the data.
    scores : dict
        CV RMSE per candidate (response units), or the reason it was skipped.

    Raises
    ------
    ModelError
        When no candidate can be fitted (e.g. too few points: the message says how many the
        least demanding candidate needs).
    """
    A, _, labels = as_matrix(X)
    v = as_vector(y, A.shape[0], labels)
    if criterion not in ("loo", "kfold"):
        raise ModelError(f"selection criterion must be 'loo' or 'kfold', got {criterion!r}")
    options = options or {}
    scores: dict[str, float | str] = {}
    best: tuple[float, Surrogate] | None = None
    needs: list[str] = []
    for kind in kinds:
        model = make_model(
            kind, transform=transform, options=options.get(kind), seed=seed, bounds=bounds
        )
        need = model.min_points(A.shape[1])
        if A.shape[0] < need:
            scores[kind] = f"skipped: needs at least {need} points"
            needs.append(f"{kind} needs at least {need} points")
            continue
        try:
            model.fit(X, v)
            if criterion == "loo":
                score = rmse(v, model.loo_predict())
            else:
                score = rmse(v, kfold_predict(model, A, v, folds, seed))
        except ModelError as exc:
            scores[kind] = f"failed: {exc}"
            continue
        if not np.isfinite(score):
            scores[kind] = "failed: non-finite CV error"
            continue
        scores[kind] = score
        if best is None or score < best[0]:
            best = (score, model)
    if best is None:
        detail = "; ".join(needs) if needs else "; ".join(f"{k}: {v}" for k, v in scores.items())
        raise ModelError(
            f"no model could be fitted to {A.shape[0]} points with {A.shape[1]} input(s): {detail}"
        )
    log.debug("model choice %s", scores)
    return best[1], scores
