"""Plan files: ``plan.csv`` (the points) plus a ``plan.toml`` sidecar (generator, parameters,
seed, package version, factors, constraints, operating points, quality metrics, stages).

Writers are atomic (temporary file, then :func:`os.replace`); the reader validates the CSV
against its sidecar; :func:`check_plan` validates a plan against a campaign's factors and
constraints and lists every offending point and column.

Layers: :func:`dumps_sidecar` / :func:`loads_sidecar` are pure text functions,
:func:`write_plan` / :func:`read_plan` do the file I/O.
"""

from __future__ import annotations

import io
import logging
import math
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from plans import constraints as _cons
from plans.constraints import Constraint
from plans.factors import Factor, as_factor
from plans.plan import LEAD_COLUMNS, TAIL_COLUMNS, Plan
from plant.errors import ConfigError, FormatError, PlanError
from plant.fileio import atomic_write_text

log = logging.getLogger(__name__)

FORMAT_VERSION = 1


# -- a small TOML writer (tomllib only reads) -----------------------------------------------
def _key(k: str) -> str:
    if k and all(c.isalnum() or c in "_-" for c in k):
        return k
    return _str(k)


def _str(s: str) -> str:
    out = s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\t", "\\t")
    return f'"{out}"'


def _value(v: Any) -> str:
    if isinstance(v, bool | np.bool_):
        return "true" if v else "false"
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        f = float(v)
        if math.isnan(f):
            return "nan"
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        return repr(f)
    if isinstance(v, str):
        return _str(v)
    if isinstance(v, Mapping):
        items = [f"{_key(str(k))} = {_value(x)}" for k, x in v.items() if x is not None]
        return "{ " + ", ".join(items) + " }" if items else "{}"
    if isinstance(v, list | tuple | np.ndarray):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise PlanError(f"cannot write {type(v).__name__} value {v!r} to TOML")


def dumps_toml(data: Mapping[str, Any]) -> str:
    """Serialise nested dicts / lists of dicts / scalars to TOML text (None is skipped)."""
    lines: list[str] = []

    def table(d: Mapping[str, Any], prefix: str) -> None:
        scalars = [
            (k, v)
            for k, v in d.items()
            if v is not None and not _is_table(v) and not _is_array_of_tables(v)
        ]
        for k, v in scalars:
            lines.append(f"{_key(str(k))} = {_value(v)}")
        for k, v in d.items():
            name = f"{prefix}{_key(str(k))}"
            if _is_table(v):
                lines.append("")
                lines.append(f"[{name}]")
                table(v, name + ".")
            elif _is_array_of_tables(v):
                for item in v:
                    lines.append("")
                    lines.append(f"[[{name}]]")
                    table(item, name + ".")

    table(data, "")
    return "\n".join(lines).lstrip("\n") + "\n"


def _is_table(v: Any) -> bool:
    return isinstance(v, Mapping)


def _is_array_of_tables(v: Any) -> bool:
    return isinstance(v, list) and len(v) > 0 and all(isinstance(x, Mapping) for x in v)


# -- sidecar ------------------------------------------------------------------------------
def _clean(obj: Any) -> Any:
    """Numpy scalars -> Python, drop None, tuples -> lists (recursively)."""
    if isinstance(obj, Mapping):
        return {str(k): _clean(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj if v is not None]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def dumps_sidecar(plan: Plan, csv_name: str) -> str:
    """The TOML sidecar text of ``plan`` whose points are in ``csv_name``."""
    meta = dict(plan.meta)
    head = {
        "format": FORMAT_VERSION,
        "csv": csv_name,
        "generator": meta.get("generator", "unknown"),
        "design": meta.get("design", "unknown"),
        "scope": meta.get("scope", "local"),
        "seed": int(meta.get("seed", 0)),
        "version": meta.get("version", "0+unknown"),
        "n_points": len(plan),
    }
    for k in ("campaign", "campaign_hash"):
        if meta.get(k):
            head[k] = str(meta[k])
    if "variables" in meta:
        head["variables"] = {k: list(v) for k, v in meta["variables"].items()}
    doc: dict[str, Any] = {"plan": head}
    doc["parameters"] = _clean(meta.get("parameters", {}))
    if meta.get("notes"):
        doc["notes"] = _clean(meta["notes"])
    doc["factors"] = [f.to_dict() for f in plan.factors]
    cons = [c.to_dict() for c in plan.constraints]
    doc["constraints"] = [_clean(c) for c in cons if c is not None]
    doc["operating_points"] = [
        {
            "op_id": int(r.op_id),
            "speed_rpm": float(r.speed_rpm),
            "torque_nm": float(r.torque_nm),
            "weight": float(r.weight),
        }
        for r in plan.operating_points.itertuples()
    ]
    q = meta.get("quality", {})
    doc["quality"] = _clean(q.get("summary", {}))
    if q.get("per_op"):
        doc["quality_per_op"] = [_clean(x) for x in q["per_op"]]
    if meta.get("stages"):
        doc["stages"] = [_clean(x) for x in meta["stages"]]
    if not doc["constraints"]:
        del doc["constraints"]
    if not doc["parameters"]:
        del doc["parameters"]
    return dumps_toml(doc)


def loads_sidecar(text: str, *, source: str = "<sidecar>") -> dict[str, Any]:
    """Parse sidecar TOML into ``factors``, ``constraints``, ``operating_points``, ``meta``.

    Raises
    ------
    FormatError
        Not TOML, missing sections, bad factor or constraint entries.
    """
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FormatError(f"not valid TOML: {exc}", path=source) from None
    if "plan" not in doc or "factors" not in doc:
        raise FormatError("sidecar needs [plan] and [[factors]]", path=source)
    try:
        factors = [Factor.from_dict(d) for d in doc["factors"]]
        cons = [_cons.from_dict(d) for d in doc.get("constraints", [])]
    except (ConfigError, KeyError, TypeError) as exc:
        raise FormatError(f"bad factor or constraint entry: {exc}", path=source) from None
    ops = pd.DataFrame(
        doc.get("operating_points", []), columns=["op_id", "speed_rpm", "torque_nm", "weight"]
    )
    head = doc["plan"]
    meta = {
        k: head[k]
        for k in ("generator", "design", "scope", "seed", "version", "campaign", "campaign_hash")
        if k in head
    }
    if "variables" in head:
        meta["variables"] = head["variables"]
    meta["parameters"] = doc.get("parameters", {})
    meta["notes"] = doc.get("notes", {})
    meta["quality"] = {"summary": doc.get("quality", {}), "per_op": doc.get("quality_per_op", [])}
    meta["stages"] = doc.get("stages", [])
    return {
        "factors": factors,
        "constraints": cons,
        "operating_points": ops,
        "meta": meta,
        "csv": head.get("csv"),
        "n_points": head.get("n_points"),
    }


# -- files --------------------------------------------------------------------------------
def _paths(path: str | Path) -> tuple[Path, Path]:
    p = Path(path)
    if p.suffix.lower() == ".toml":
        return p.with_suffix(".csv"), p
    if p.suffix.lower() != ".csv":
        p = p.with_suffix(p.suffix + ".csv") if p.suffix else p.with_suffix(".csv")
    return p, p.with_suffix(".toml")


def _atomic_write(path: Path, text: str) -> None:
    atomic_write_text(path, text)


def dumps_csv(plan: Plan) -> str:
    """The plan points as CSV text (full float precision)."""
    buf = io.StringIO()
    plan.points.to_csv(buf, index=False, float_format="%.17g", lineterminator="\n")
    return buf.getvalue()


def write_plan(plan: Plan, path: str | Path) -> tuple[Path, Path]:
    """Write ``plan.csv`` and its ``plan.toml`` sidecar atomically.

    Parameters
    ----------
    plan : Plan
        The plan.
    path : path
        The CSV path (``.toml`` is accepted too; the pair shares the stem).

    Returns
    -------
    (Path, Path)
        CSV and sidecar paths.
    """
    csv_path, toml_path = _paths(path)
    csv_text = dumps_csv(plan)
    side = dumps_sidecar(plan, csv_path.name)
    _atomic_write(csv_path, csv_text)
    _atomic_write(toml_path, side)
    log.info("wrote %s (%d points) and %s", csv_path, len(plan), toml_path)
    return csv_path, toml_path


def read_plan(path: str | Path) -> Plan:
    """Read a plan (CSV + sidecar) and validate the CSV against the sidecar.

    Raises
    ------
    FormatError
        Missing files, bad CSV (missing columns, non-numeric or NaN values, repeated point
        ids, unknown operating point ids), point count not matching the sidecar.
    """
    csv_path, toml_path = _paths(path)
    for p in (csv_path, toml_path):
        if not p.is_file():
            raise FormatError("file does not exist", path=str(p))
    side = loads_sidecar(toml_path.read_text(encoding="utf-8"), source=str(toml_path))
    try:
        df = pd.read_csv(csv_path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise FormatError(f"not a readable CSV: {exc}", path=str(csv_path)) from None
    names = [f.name for f in side["factors"]]
    want = LEAD_COLUMNS + names + TAIL_COLUMNS
    missing = [c for c in want if c not in df.columns]
    if missing:
        raise FormatError(f"missing column(s) {', '.join(missing)}", path=str(csv_path), line=1)
    extra = [c for c in df.columns if c not in want]
    if extra:
        raise FormatError(
            f"column(s) {', '.join(extra)} are not factors of the sidecar",
            path=str(csv_path),
            line=1,
        )
    for c in want:
        vals = pd.to_numeric(df[c], errors="coerce")
        bad = np.flatnonzero(~np.isfinite(vals.to_numpy(dtype=float)))
        if len(bad):
            raise FormatError(
                f"column {c!r}: non-numeric or missing value {df[c].iloc[bad[0]]!r}",
                path=str(csv_path),
                line=int(bad[0]) + 2,
            )
        df[c] = vals
    for c in ("point_id", "op_id", "stage", "order"):
        v = df[c].to_numpy(dtype=float)
        frac = np.flatnonzero(v != np.round(v))
        if len(frac):
            raise FormatError(
                f"column {c!r} must hold integers", path=str(csv_path), line=int(frac[0]) + 2
            )
        df[c] = v.astype(int)
    dup = np.flatnonzero(df["point_id"].duplicated().to_numpy())
    if len(dup):
        raise FormatError(
            f"point_id {int(df['point_id'].iloc[dup[0]])} repeats",
            path=str(csv_path),
            line=int(dup[0]) + 2,
        )
    ops = side["operating_points"]
    if len(ops):
        unknown = np.flatnonzero(~df["op_id"].isin(ops["op_id"]).to_numpy())
        if len(unknown):
            raise FormatError(
                f"op_id {int(df['op_id'].iloc[unknown[0]])} is not an operating "
                "point of the sidecar",
                path=str(csv_path),
                line=int(unknown[0]) + 2,
            )
    if side["n_points"] is not None and int(side["n_points"]) != len(df):
        raise FormatError(
            f"{len(df)} points but the sidecar says {side['n_points']}", path=str(csv_path)
        )
    return Plan(
        points=df,
        factors=side["factors"],
        meta=side["meta"],
        operating_points=ops,
        constraints=side["constraints"],
    )


def check_plan(
    plan: Plan,
    factors: Sequence[Factor] | Mapping[str, Factor],
    constraints: Iterable[Constraint] | None = None,
) -> None:
    """Validate ``plan`` against a campaign's factors and constraints.

    Parameters
    ----------
    plan : Plan
        The plan.
    factors : sequence of Factor, or mapping of name to factor-like
        The campaign's factors (plans Factors, or the campaign's ``factors`` table).
    constraints : iterable, optional
        Constraints (plans objects, the campaign's ``constraints`` list, dicts, callables).

    Raises
    ------
    PlanError
        Listing every problem in ``problems``: a plan column that is not a factor, a factor
        missing from the plan, a value outside its bounds or off its discrete grid, a violated
        constraint (each naming the point id and the column or constraint).
    """
    if isinstance(factors, Mapping):
        fl = [as_factor(f, str(n)) for n, f in factors.items()]
    else:
        fl = [as_factor(f) for f in factors]
    by = {f.name: f for f in fl}
    pts = plan.points
    problems: list[str] = []
    plan_names = plan.factor_names
    for n in plan_names:
        if n not in by:
            problems.append(
                f"column {n!r}: not a factor of the campaign (factors: {', '.join(sorted(by))})"
            )
    for n in by:
        if n not in pts.columns:
            problems.append(f"factor {n!r}: missing from the plan")
    ids = pts["point_id"].to_numpy()
    for n, f in by.items():
        if n not in pts.columns:
            continue
        v = pts[n].to_numpy(dtype=float)
        tol = 1e-9 * max(1.0, f.high - f.low)
        out = np.flatnonzero((v < f.low - tol) | (v > f.high + tol) | ~np.isfinite(v))
        problems.extend(
            f"point {int(ids[i])}: {n}={v[i]:g} outside {f.low:g}..{f.high:g}" for i in out
        )
        if f.discrete:
            off = np.flatnonzero(~f.on_grid(v) & np.isin(np.arange(len(v)), out, invert=True))
            problems.extend(
                f"point {int(ids[i])}: {n}={v[i]:g} is not one of the allowed "
                f"values of the discrete factor"
                for i in off
            )
    cons = [_cons.as_constraint(c) for c in (constraints or [])]
    if cons:
        known = set(pts.columns)
        usable = []
        for c in cons:
            miss = [v for v in c.variables if v not in known]
            if miss:
                problems.append(f"constraint {c.label!r}: unknown factor(s) {', '.join(miss)}")
            else:
                usable.append(c)
        problems.extend(
            f"point {int(ids[i])}: violates {label!r}" for i, label in _cons.violations(pts, usable)
        )
    if problems:
        head = (
            problems[0]
            if len(problems) == 1
            else (
                f"plan does not match the campaign: {len(problems)} problems (first: {problems[0]})"
            )
        )
        raise PlanError(head, problems=problems)
