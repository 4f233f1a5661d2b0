"""``calibrate fit --store FILE [CAMPAIGN.toml] [--models-dir DIR] [--json]``.

Fits one surrogate per response of the campaign's ``[responses]`` (``[model]`` settings: type
or automatic choice by cross-validated error, local or global scope), prints the quality
table (model chosen, RMSE, R^2, LOO RMSE, k-fold CV RMSE, outliers) and saves the models
(JSON + NPZ) to ``--models-dir`` (default: ``<store>_models`` next to the store).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

from calibrate.cli import add_json, emit

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``calibrate fit``."""
    p = sub.add_parser(
        "fit",
        parents=[common],
        help="fit surrogate models to a store's measurements",
        description="Fit a surrogate model per response to the measured points of a store "
        "and print the quality table. The campaign is read from the store unless "
        "CAMPAIGN.toml is given.",
    )
    p.add_argument("--store", required=True, metavar="FILE", help="measurement store (SQLite)")
    p.add_argument(
        "campaign",
        nargs="?",
        metavar="CAMPAIGN.toml",
        help="campaign file (default: the campaign kept in the store)",
    )
    p.add_argument(
        "--models-dir",
        metavar="DIR",
        help="where to save the models (default: <store>_models next to the store)",
    )
    p.add_argument("--no-kfold", action="store_true", help="skip the k-fold CV figure (faster)")
    add_json(p)
    p.set_defaults(func=run)


def resolve_campaign(path: str | None, store_text: str) -> Any:
    """The campaign from ``path``, else from the text kept in the store (TOML or JSON)."""
    from calibrate import campaign as cmp
    from plant.errors import ConfigError

    if path:
        return cmp.load_file(path)
    text = store_text.strip()
    if text.startswith("{"):
        try:
            camp = cmp.Campaign.model_validate(json.loads(text))
        except (json.JSONDecodeError, ValueError) as exc:
            raise ConfigError(f"the campaign kept in the store is unusable: {exc}") from None
        return camp
    return cmp.loads(store_text, source="<campaign in store>")


def fit_from_store(
    store_path: str, campaign_path: str | None, *, kfold: bool = True
) -> tuple[Any, Any, Any]:
    """Read a store and its campaign and fit the models: ``(fitted, campaign, store_data)``."""
    from calibrate.fitting import fit_responses, load_store
    from plant.errors import ConfigError

    data = load_store(store_path)
    camp = resolve_campaign(campaign_path, data.campaign_text)
    factors = list(data.meta.get("factors") or camp.factors)
    unknown = [f for f in factors if f not in camp.factors]
    if unknown:
        raise ConfigError(f"store factors {unknown} are not factors of the campaign")
    if campaign_path and data.meta.get("hash") and camp.source_hash != data.meta["hash"]:
        log.warning("campaign file differs from the one the store was measured with")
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
            "store": str(store_path),
        },
    )
    return fitted, camp, data


def default_models_dir(store: str) -> Path:
    p = Path(store)
    return p.with_name(f"{p.stem}_models")


def _fmt(v: Any, spec: str = "{:.4g}") -> str:
    return "-" if v is None else spec.format(v)


def quality_text(rows: list[dict[str, Any]]) -> str:
    """The quality table as text."""
    head = [
        "response",
        "model",
        "scope",
        "transform",
        "n",
        "RMSE",
        "R2",
        "LOO RMSE",
        "CV RMSE",
        "outliers",
    ]
    body = [
        [
            r["response"],
            r["model"],
            r["scope"],
            r["transform"],
            str(r["n"]),
            _fmt(r["rmse"]),
            _fmt(r["r2"], "{:.4f}"),
            _fmt(r["loo_rmse"]),
            _fmt(r["cv_rmse"]),
            ",".join(str(o) for o in r["outliers"][:8]) + ("..." if len(r["outliers"]) > 8 else "")
            or "-",
        ]
        for r in rows
    ]
    widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(head)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))]
    lines += ["  ".join(c.ljust(w) for c, w in zip(b, widths, strict=True)) for b in body]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    fitted, camp, _ = fit_from_store(args.store, args.campaign, kfold=not args.no_kfold)
    out = Path(args.models_dir) if args.models_dir else default_models_dir(args.store)
    fitted.save(out)
    rows = fitted.quality_table()
    payload = {
        "campaign": camp.campaign.name,
        "campaign_hash": camp.source_hash,
        "models_dir": str(out),
        "responses": rows,
        "feasibility_classifier": fitted.feasibility is not None,
    }
    emit(args, payload, quality_text(rows) + f"\nmodels saved to {out}")
    return 0
