"""``calibrate optimise --store FILE CAMPAIGN.toml [-o result/] [--json]``.

Fits the models (or loads them with ``--models-dir``), optimises the campaign's weighted
cycle (``[optimisation]``: objective, per-point limits, weighted budgets, margin, smoothness),
traces a fuel vs NOx Pareto front per operating point and fills the ``[maps]``. Writes, via
a temporary directory renamed into place:

- ``result.json``: campaign name and hash, settings and predicted responses per operating
  point, cycle totals, budgets, binding constraints, map clamping report;
- ``calibration.json``: the filled maps as CalibrationData (plant.ecu.formats JSON);
- ``pareto.csv``: the Pareto fronts (``op_id`` column);
- ``models/``: the fitted models.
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
    """Add ``calibrate optimise``."""
    p = sub.add_parser(
        "optimise",
        parents=[common],
        help="optimise settings and fill the ECU maps",
        description="Optimise the weighted cycle on the fitted models (budgets, limits, "
        "smoothness), trace Pareto fronts and fill the ECU maps.",
    )
    p.add_argument("--store", required=True, metavar="FILE", help="measurement store (SQLite)")
    p.add_argument("campaign", metavar="CAMPAIGN.toml", help="campaign file")
    p.add_argument(
        "-o",
        "--output",
        metavar="DIR",
        default="result",
        help="result directory (default: ./result)",
    )
    p.add_argument(
        "--models-dir",
        metavar="DIR",
        help="use models saved by 'calibrate fit' instead of fitting again",
    )
    p.add_argument("--no-pareto", action="store_true", help="skip the Pareto fronts")
    add_json(p)
    p.set_defaults(func=run)


def _clean(v: Any) -> Any:
    import math

    import numpy as np

    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def build_result(camp: Any, fitted: Any, opt: Any) -> dict[str, Any]:
    """The ``result.json`` document."""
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
    return _clean(
        {
            "campaign": camp.campaign.name,
            "campaign_hash": camp.source_hash,
            "objective": camp.optimisation.objective,
            "method": cyc.method,
            "points": points,
            "totals": cyc.totals,
            "budget": cyc.budget,
            "binding": cyc.binding,
            "smoothness": camp.optimisation.smoothness,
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


def write_result(out: Path, camp: Any, fitted: Any, opt: Any) -> dict[str, Any]:
    """Write the result directory atomically (temporary sibling, then rename)."""
    from calibrate.maps import to_calibration
    from plant.fileio import atomic_directory

    out = Path(out)
    with atomic_directory(out) as tmp:
        doc = build_result(camp, fitted, opt)
        (tmp / "result.json").write_text(
            json.dumps(doc, indent=1, allow_nan=False), encoding="utf-8"
        )
        cal = to_calibration(
            opt.maps,
            provenance={
                "tool": "hil-calibrate optimise",
                "campaign": camp.campaign.name,
                "campaign_hash": camp.source_hash,
            },
        )
        _dump_calibration(cal, tmp / "calibration.json")
        opt.pareto.to_csv(tmp / "pareto.csv", index=False)
        fitted.save(tmp / "models")
    return doc


def _dump_calibration(cal: Any, path: Path) -> None:
    from plant.ecu.formats import dump_file

    dump_file(cal, path)


def _text(doc: dict[str, Any], out: Path) -> str:
    factors = list(doc["points"][0]["settings"]) if doc["points"] else []
    lines = [
        f"campaign {doc['campaign']}: {doc['objective']} minimised over "
        f"{len(doc['points'])} operating points ({doc['method']})"
    ]
    head = ["op", "speed", "torque", "weight", *factors, doc["objective"]]
    lines.append("  ".join(f"{h:>10}" for h in head))
    for p in doc["points"]:
        vals = [
            str(p["op_id"]),
            f"{p['speed_rpm']:.0f}",
            f"{p['torque_nm']:.1f}",
            f"{p['weight']:.3f}",
            *[f"{p['settings'][f]:.3f}" for f in factors],
            f"{p['predicted'][doc['objective']]['mean']:.4g}",
        ]
        lines.append("  ".join(f"{v:>10}" for v in vals))
    lines.append("weighted totals: " + ", ".join(f"{k} {v:.4g}" for k, v in doc["totals"].items()))
    for k, b in doc["budget"].items():
        lines.append(f"budget {k}: {b['used']:.4g} of {b['limit']:.4g}")
    if doc["clamped"]:
        lines.append(f"{len(doc['clamped'])} map cell(s) clamped to factor bounds")
    lines.append(f"written to {out}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from calibrate import campaign as cmp
    from calibrate.cli.fit_cmd import fit_from_store
    from calibrate.fitting import FittedSet
    from calibrate.optimise.campaign import optimise_campaign

    camp = cmp.load_file(args.campaign)
    if args.models_dir:
        fitted = FittedSet.load(args.models_dir)
    else:
        fitted, camp, _ = fit_from_store(args.store, args.campaign, kfold=False)
    opt = optimise_campaign(fitted, camp, pareto=not args.no_pareto)
    out = Path(args.output)
    doc = write_result(out, camp, fitted, opt)
    emit(args, {**doc, "output": str(out)}, _text(doc, out))
    return 0
