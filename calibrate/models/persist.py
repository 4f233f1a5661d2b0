"""Saving and loading fitted models: JSON (settings, scalars) + NPZ (arrays), no pickle.

A model ``name`` is two files: ``name.json`` (format name, version, class, constructor
settings, output transform, feature names, fitted scalars) and ``name.npz`` (training data,
input scaling and fitted arrays; read with ``allow_pickle=False``). Files are written to a
temporary name and renamed, so a crash never leaves a half-written model. A reloaded model
predicts identically (same arrays, same code path).
"""

from __future__ import annotations

import io
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from calibrate.jsonio import to_jsonable
from calibrate.models.base import Surrogate
from calibrate.models.selection import MODEL_CLASSES
from calibrate.models.transforms import OutputTransform
from plant import fileio
from plant.errors import FormatError

log = logging.getLogger(__name__)

FORMAT = "hil-calibrate.model"
VERSION = 1


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    fileio.atomic_write_text(path, text)


def atomic_write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` to ``path`` (.npz, no pickled objects) atomically."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    fileio.atomic_write_bytes(path, buf.getvalue())


def model_to_state(model: Surrogate) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The JSON document and the arrays describing fitted ``model``."""
    model._check_fitted()
    meta, arrays = model._get_state()
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "class": model.kind,
        "params": to_jsonable(model.get_params()),
        "transform": model.transform_.get_state(),
        "features": (
            list(model.feature_names_in_) if hasattr(model, "feature_names_in_") else None
        ),
        "n_features": int(model.n_features_in_),
        "sigma": {
            "floor": float(getattr(model, "sd_floor_", 0.0)),
            "scale": float(getattr(model, "sd_scale_", 1.0)),
        },
        "state": to_jsonable(meta),
    }
    out = {
        "X_train": model.X_train_,
        "y_train": model.y_train_,
        "x_low": model.x_low_,
        "x_high": model.x_high_,
    }
    for k, v in arrays.items():
        out[f"m_{k}"] = np.asarray(v)
    return doc, out


def model_from_state(
    doc: dict[str, Any], arrays: dict[str, np.ndarray], source: str = "<model>"
) -> Surrogate:
    """Rebuild a fitted model from :func:`model_to_state` output."""
    if doc.get("format") != FORMAT:
        raise FormatError(f"not a model file (format {doc.get('format')!r})", path=source)
    if int(doc.get("version", 0)) > VERSION:
        raise FormatError(
            f"model file version {doc.get('version')} is newer than supported ({VERSION})",
            path=source,
        )
    kind = doc.get("class")
    if kind not in MODEL_CLASSES:
        raise FormatError(f"unknown model class {kind!r}", path=source)
    try:
        model = MODEL_CLASSES[kind](**doc["params"])
        model.transform_ = OutputTransform.from_state(doc["transform"])
        model.X_train_ = arrays["X_train"]
        model.y_train_ = arrays["y_train"]
        model.x_low_ = arrays["x_low"]
        model.x_high_ = arrays["x_high"]
        model.n_features_in_ = int(doc["n_features"])
        if doc.get("features") is not None:
            model.feature_names_in_ = np.asarray(doc["features"], dtype=object)
        model._set_state(doc["state"], {k[2:]: v for k, v in arrays.items() if k.startswith("m_")})
        sig = doc.get("sigma") or {}
        model.sd_floor_ = float(sig.get("floor", 0.0))
        model.sd_scale_ = float(sig.get("scale", 1.0))
    except (KeyError, TypeError, ValueError) as exc:
        raise FormatError(f"model file is incomplete or damaged: {exc}", path=source) from None
    return model


def save_model(model: Surrogate, path: str | Path) -> tuple[Path, Path]:
    """Save fitted ``model`` as ``path.json`` + ``path.npz`` (suffix of ``path`` ignored)."""
    base = Path(path)
    base = base.with_suffix("") if base.suffix in (".json", ".npz") else base
    base.parent.mkdir(parents=True, exist_ok=True)
    doc, arrays = model_to_state(model)
    jpath, npath = base.with_name(base.name + ".json"), base.with_name(base.name + ".npz")
    atomic_write_npz(npath, arrays)
    atomic_write_text(jpath, json.dumps(doc, indent=1, allow_nan=False))
    return jpath, npath


def load_model(path: str | Path) -> Surrogate:
    """Load a model saved by :func:`save_model` (``path`` with or without suffix)."""
    base = Path(path)
    base = base.with_suffix("") if base.suffix in (".json", ".npz") else base
    jpath, npath = base.with_name(base.name + ".json"), base.with_name(base.name + ".npz")
    for p in (jpath, npath):
        if not p.is_file():
            raise FormatError("model file is missing", path=str(p))
    try:
        doc = json.loads(jpath.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise FormatError(f"not valid JSON: {exc}", path=str(jpath)) from None
    with np.load(npath, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return model_from_state(doc, arrays, source=str(jpath))
